"""The xArm gripper, driven over its arm's controller connection (Modbus through the arm, `XArmLink`).

Every gripper call is a Modbus transaction through the control box (tens of ms), so the driver's own thread does
them at `rate_hz`: it sends the latest target when it changed (`set_gripper_position(wait=False)`, never blocking
`command()`'s caller) and polls `get_gripper_position()`; `read()` hands those polls out. A gripper fault is
named (the SDK's table) and the gripper re-enabled, as UFACTORY advises; a lost link names the IP.
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from collect.clock import Ticker, now_ns
from collect.devices import DeviceError, GripperState, Role, Stamp, StreamInfo
from collect.drivers.xarm_errors import describe_code, describe_gripper_error
from collect.drivers.xarm_link import XArmLink, check_ip, config_error, result_code, shared_link

if TYPE_CHECKING:
    from collect.config import BuildContext

GRIPPER_OPEN = 850.0  # xArm gripper units: 0 closed, 850 open


@dataclass(frozen=True)
class XArmGripperConfig:
    """The xArm gripper on the arm's end, driven over the same controller connection (Modbus through the arm)."""

    type: ClassVar[str] = "xarm-gripper"
    ip: str = ""  # the control box's IP address: the same as the arm's
    rate_hz: float = 30.0  # position polls per second (each is a slow Modbus transaction)
    speed: float = 5000.0  # r/min, 1..5000
    connect_timeout_s: float = 2.0  # to reach the controller, if the gripper is the first to connect

    def __post_init__(self) -> None:
        check_ip("xarm-gripper", self.ip)
        if not 0 < self.rate_hz <= 50:
            raise config_error(
                f"xarm-gripper: rate_hz = {self.rate_hz}: use 1..50 (each poll is a Modbus round trip)"
            )
        if not 1 <= self.speed <= 5000:
            raise config_error(f"xarm-gripper: speed = {self.speed}: use 1..5000 r/min")
        if self.connect_timeout_s <= 0:
            raise config_error("xarm-gripper: connect_timeout_s must be > 0")

    def build(self, role: Role, ctx: BuildContext) -> XArmGripper:
        return XArmGripper(role, self, shared_link(ctx, self.ip, self.connect_timeout_s))


class XArmGripper:
    """The xArm gripper: its own thread sends the latest target (never blocking the caller for a Modbus round
    trip) and polls the position at `rate_hz`; `read()` hands out those polls."""

    def __init__(self, role: Role, config: XArmGripperConfig, link: XArmLink) -> None:
        self.name = f"xarm-gripper@{config.ip}"
        self.role = role
        self.config = config
        self._link = link
        self._api: Any = None
        self._cond = threading.Condition()
        self._samples: deque[GripperState] = deque(maxlen=64)
        self._error: str | None = None
        self._pending: float | None = None
        self._target = GRIPPER_OPEN
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_reenable_ns = 0
        self.sent = 0  # position commands sent

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "gripper", self.config.rate_hz)]

    def open(self) -> None:
        if self._api is not None:
            return
        api = self._link.acquire(self.name)
        try:
            for step, call in (
                ("set_gripper_enable", lambda: api.set_gripper_enable(True)),
                ("set_gripper_mode", lambda: api.set_gripper_mode(0)),
                ("set_gripper_speed", lambda: api.set_gripper_speed(self.config.speed)),
            ):
                code = result_code(call())
                if code != 0:
                    raise DeviceError(
                        f"{self.name}: {step} returned {describe_code(code)}: check the gripper's cable at the arm's "
                        "end, that UFACTORY Studio's end effector is the xArm Gripper, and that the arm has no error"
                    )
            ret = api.get_gripper_position()
            if result_code(ret) == 0 and isinstance(ret, tuple | list) and ret[1] is not None:
                self._target = float(ret[1])
        except BaseException:
            self._link.release()
            raise
        self._api = api
        self._stop.clear()
        self._error = None
        self._thread = threading.Thread(target=self._loop, args=(api,), name=f"{self.name}-poll", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._api is None:
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._api = None
        self._link.release()

    def command(self, position: float) -> None:
        """Set the target opening (0 closed .. 850 open); the gripper's thread sends it on its next tick."""
        target = float(np.clip(position, 0.0, GRIPPER_OPEN))
        with self._cond:
            if target != self._target or self._pending is not None:
                self._pending = target
            self._target = target

    def read(self, timeout_s: float = 1.0) -> GripperState:
        if self._api is None:
            raise DeviceError(f"{self.name} is not open; open the rig before reading it")
        with self._cond:
            self._cond.wait_for(lambda: bool(self._samples) or self._error is not None, timeout_s)
            if self._samples:
                return self._samples.popleft()
            if self._error is not None:
                error, self._error = self._error, None
                raise DeviceError(error)
        raise DeviceError(
            f"{self.name}: no gripper position for {timeout_s:.1f} s (Modbus reads through the arm)"
        )

    def _loop(self, api: Any) -> None:
        ticker = Ticker(self.config.rate_hz)
        while ticker.wait(self._stop):
            with self._cond:
                target, self._pending = self._pending, None
            try:
                if target is not None:
                    code = result_code(api.set_gripper_position(target, wait=False, wait_motion=False))
                    self.sent += 1
                    if code != 0:
                        self._failed(api, code, "setting its position")
                        with self._cond:  # send it again next tick
                            self._pending = self._target if self._pending is None else self._pending
                        continue
                before = now_ns()
                ret = api.get_gripper_position()
                after = now_ns()
            except Exception as e:
                self._report(f"{self.name}: the SDK raised {e!r}")
                continue
            code = result_code(ret)
            value = ret[1] if isinstance(ret, tuple | list) and len(ret) > 1 else None
            if code != 0 or value is None:
                self._failed(api, code, "reading its position")
                continue
            with self._cond:
                self._seq += 1
                # the position is sampled mid-transaction and arrives at its end
                stamp = Stamp(capture_ns=(before + after) // 2, receive_ns=after, seq=self._seq)
                self._samples.append(GripperState(stamp, position=float(value), target=self._target))
                self._cond.notify_all()

    def _failed(self, api: Any, code: int, doing: str) -> None:
        if code == -1 or not api.connected:
            self._report(
                f"{self.name}: lost the connection to the controller at {self.config.ip} while {doing}: check the "
                "Ethernet cable and that the control box is on"
            )
            return
        detail = describe_code(code)
        if code == 102:  # a gripper fault: fetch which, and re-enable it (UFACTORY's advice) now and then
            with contextlib.suppress(Exception):
                ret = api.get_gripper_err_code()
                if result_code(ret) == 0 and ret[1]:
                    detail = describe_gripper_error(int(ret[1]))
            if now_ns() - self._last_reenable_ns > 2e9:
                self._last_reenable_ns = now_ns()
                with contextlib.suppress(Exception):
                    api.clean_gripper_error()
                    api.set_gripper_enable(True)
                detail += "; re-enabling it"
        self._report(f"{self.name}: {doing} failed: {detail}")

    def _report(self, message: str) -> None:
        with self._cond:
            self._error = message
            self._cond.notify_all()
