"""The connection to an xArm control box, shared by the arm and gripper drivers, and `probe()` for `vtam doctor`.

`XArmLink` holds one `xarm.wrapper.XArmAPI` per control-box IP (the drivers get it through
`BuildContext.shared(f"xarm:{ip}", ...)`): the first `acquire()` checks the command port answers (a plain TCP
connect with a short timeout, so an absent arm fails fast and says what to check), imports the SDK and connects
with `is_radian=True, report_type='real'`; the last `release()` disconnects. Also here: what the SDK's results
mean (`result_code`), and the SDK's pose [mm, rad] as a 4x4 transform in metres and back.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from collect.devices import DeviceError
from collect.drivers import Found
from collect.drivers.xarm_errors import describe_code, describe_error, describe_warning
from collect.geometry import rpy_matrix, transform

if TYPE_CHECKING:
    from collect.config import BuildContext

CONTROL_PORT = 502  # the controller's command port: probed first, so an absent arm fails fast
REPORT_PORT = (
    30003  # its 'real' report stream, which a controller starts pushing as soon as a client connects
)
MODE_NAMES = {
    0: "position",
    1: "servo",
    2: "joint teaching (free drive)",
    3: "cartesian teaching",
    4: "joint velocity",
    5: "cartesian velocity",
    6: "online joint planning",
    7: "online cartesian planning",
}
STATE_NAMES = {0: "ready", 1: "moving", 2: "ready", 3: "paused", 4: "stopped", 5: "stopped"}


def config_error(message: str) -> Exception:
    from collect.config import ConfigError

    return ConfigError(message)


def check_ip(kind: str, ip: str) -> None:
    if not ip.strip():
        raise config_error(
            f'{kind}: ip is not set: set it to the control box\'s IP address, e.g. ip = "192.168.1.200" '
            "(the factory default is 192.168.1.xxx, printed on the control box)"
        )
    if any(c.isspace() for c in ip):
        raise config_error(
            f'{kind}: ip = {ip!r} has spaces in it: write the address alone, e.g. "192.168.1.200"'
        )


def shared_link(ctx: BuildContext, ip: str, timeout_s: float) -> XArmLink:
    link = ctx.shared(f"xarm:{ip}", lambda: XArmLink(ip, connect_timeout_s=timeout_s))
    assert isinstance(link, XArmLink)
    return link


def result_code(ret: Any) -> int:
    """The SDK returns a bare code from set_* calls and (code, value) from get_* calls (and, from a few, either)."""
    return int(ret[0] if isinstance(ret, tuple | list) else ret)


def unreachable(ip: str, timeout_s: float, port: int | None = None) -> str | None:
    """Why no xArm controller answers at `ip`, or None when one does, found out within about 2 x `timeout_s`.

    The command port must accept a connection, and the report port must then push data: that tells a control
    box from another device at the address (the SDK itself would take ~12 s to give up on one)."""
    port = CONTROL_PORT if port is None else port
    try:
        with socket.create_connection((ip, port), timeout=timeout_s):
            pass
    except TimeoutError:
        reason = f"no answer within {timeout_s:g} s"
    except ConnectionRefusedError:
        reason = "connection refused: something is at that address, but no xArm controller is listening"
    except OSError as e:
        reason = e.strerror or str(e)
    else:
        return _not_reporting(ip, port, timeout_s)
    return (
        f"cannot reach the xArm controller at {ip}:{port} ({reason}): check the IP in rig.toml (the control "
        "box's address, factory default 192.168.1.xxx), the Ethernet cable, that the control box is switched "
        "on, and that this PC has an address on the same subnet (e.g. 192.168.1.100/24)"
    )


def _not_reporting(ip: str, port: int, timeout_s: float) -> str | None:
    try:
        with socket.create_connection((ip, REPORT_PORT), timeout=timeout_s) as report:
            report.settimeout(timeout_s)
            if report.recv(4):
                return None
            reason = "it closed the connection"
    except TimeoutError:
        reason = f"nothing arrived within {timeout_s:g} s"
    except OSError as e:
        reason = e.strerror or str(e)
    return (
        f"{ip}:{port} accepts connections, but no xArm state report came on port {REPORT_PORT} ({reason}): "
        "this is probably not the xArm's control box (check the IP in rig.toml), or the controller is still "
        "booting (wait a minute and retry)"
    )


def load_sdk() -> Any:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as e:
        raise DeviceError(
            f"the xArm SDK is not installed ({e}): pip install xarm-python-sdk (it imports as `xarm`; the "
            "unrelated PyPI package named `xarm` is not it)"
        ) from e
    return XArmAPI


class XArmLink:
    """One SDK connection to one controller, shared by the arm and the gripper on it: the first `acquire()`
    connects, the last `release()` disconnects."""

    def __init__(self, ip: str, *, connect_timeout_s: float = 2.0) -> None:
        self.ip = ip
        self.connect_timeout_s = connect_timeout_s
        self.api: Any = None
        self._users = 0
        self._lock = threading.Lock()

    def acquire(self, who: str) -> Any:
        with self._lock:
            if self._users == 0:
                self.api = self._connect(who)
            self._users += 1
            return self.api

    def release(self) -> None:
        with self._lock:
            self._users = max(0, self._users - 1)
            if self._users == 0 and self.api is not None:
                api, self.api = self.api, None
                with contextlib.suppress(Exception):
                    api.disconnect()

    def _connect(self, who: str) -> Any:
        problem = unreachable(self.ip, self.connect_timeout_s)
        if problem is not None:
            raise DeviceError(f"{who}: {problem}")
        api_class = load_sdk()
        try:
            api = api_class(self.ip, is_radian=True, do_not_open=True, report_type="real")
            api.connect()
        except Exception as e:  # the SDK raises a bare Exception('connect socket failed') and the like
            raise DeviceError(
                f"{who}: the controller at {self.ip} answers, but the SDK could not connect ({e}): check that no "
                "other program holds the arm (UFACTORY Studio's live control, another vtam) and that the "
                "firmware is up to date"
            ) from e
        if not api.connected:
            raise DeviceError(
                f"{who}: the SDK did not connect to {self.ip}; power-cycle the control box and retry"
            )
        return api


# ---- poses -----------------------------------------------------------------------------------------------------
def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """The SDK's pose [x, y, z (mm), roll, pitch, yaw (rad)] as a 4x4 transform in metres."""
    x, y, z, roll, pitch, yaw = (float(v) for v in pose[:6])
    return transform(rpy_matrix(roll, pitch, yaw), [x / 1000.0, y / 1000.0, z / 1000.0])


def matrix_to_pose(matrix: np.ndarray) -> list[float]:
    """A 4x4 transform (m) as the SDK's [x, y, z (mm), roll, pitch, yaw (rad)] (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r = matrix[:3, :3]
    pitch = float(np.arctan2(-r[2, 0], np.hypot(r[0, 0], r[1, 0])))
    if np.hypot(r[0, 0], r[1, 0]) < 1e-9:  # pitch +-90 deg: roll and yaw share an axis, all goes to roll
        roll, yaw = float(np.arctan2(-r[1, 2], r[1, 1])), 0.0
    else:
        roll, yaw = float(np.arctan2(r[2, 1], r[2, 2])), float(np.arctan2(r[1, 0], r[0, 0]))
    x, y, z = (float(v) * 1000.0 for v in matrix[:3, 3])
    return [x, y, z, roll, pitch, yaw]


# ---- vtam doctor -----------------------------------------------------------------------------------------------
def probe(ip: str, timeout_s: float = 1.0, *, port: int | None = None) -> Found:
    """What `vtam doctor` says about the arm at `ip`: reachable, firmware, mode, state and errors in words.

    The command port is tried first with a plain TCP connect (`timeout_s`), so an absent arm fails fast."""
    found = Found(kind="arm", name="UFACTORY xArm", ident=ip)
    problem = unreachable(ip, timeout_s, port)
    if problem is not None:
        found.problems.append(problem)
        return found
    found.details["reachable"] = "yes"
    try:
        api_class = load_sdk()
    except DeviceError as e:
        found.problems.append(str(e))
        return found
    api: Any = None
    reported = threading.Event()
    try:
        api = api_class(ip, is_radian=True, do_not_open=True, report_type="real")
        api.connect()
        api.register_report_callback(
            lambda _data: reported.set(), report_cartesian=False, report_joints=False
        )
        reported.wait(min(timeout_s, 0.5))
        code, version = api.get_version()
        if result_code(code) == 0 and version:
            found.details["firmware"] = str(version)
        code, state = api.get_state()
        if result_code(code) == 0:
            found.details["state"] = f"{state} ({STATE_NAMES.get(int(state), 'unknown')})"
        found.details["mode"] = f"{api.mode} ({MODE_NAMES.get(int(api.mode), 'unknown')})"
        ret = api.get_err_warn_code()
        if result_code(ret) == 0:
            error, warn = (int(v) for v in ret[1][:2])
            found.details["error"] = str(error)
            found.details["warning"] = str(warn)
            if error:
                found.problems.append(describe_error(error))
            if warn:
                found.problems.append(describe_warning(warn))
        else:
            found.problems.append(f"reading the error codes returned {describe_code(result_code(ret))}")
    except Exception as e:
        found.problems.append(
            f"the controller at {ip} answers on port {CONTROL_PORT if port is None else port}, but the SDK could "
            f"not talk to it ({e}): check that no other program holds the arm and that the firmware is up to date"
        )
    finally:
        if api is not None:
            with contextlib.suppress(Exception):
                api.disconnect()
    return found
