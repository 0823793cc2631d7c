"""The UFACTORY xArm6 through `xarm-python-sdk` (imports as `xarm`); its gripper is `xarm_gripper`.

This module is the xArm's public face: the arm (`XArm6Config`, "xarm6"), the gripper (`XArmGripperConfig`,
"xarm-gripper") and `probe()` for `vtam doctor` are all importable from here.

Link: one `XArmAPI` per control-box IP (`xarm_link.XArmLink`, shared by the arm and the gripper), opened with
`report_type='real'`: the controller pushes state, mode, joint angles and TCP pose on port 30003 at ~100 Hz and
the SDK calls our report callback from its report thread. That stream carries no error codes, so a monitor
thread polls `get_err_warn_code()` at 10 Hz.

State: joints are the report's first six angles; the TCP pose recorded is the app's kinematic model
(`collect.kinematics`, the gripper TCP 172 mm past the flange) applied to them, the frame every command is given
in, whatever TCP offset the controller has been set to. The controller's own pose (mm, rad) is converted to
metres and a rotation matrix and compared: a different TCP offset is noted once, and online-cartesian commands
are sent in the controller's frame. The capture time is the receive time minus the report's known latency.

Commands are streamed in servo mode 1 (`set_servo_angle_j`: the latest target at full speed, so every step must
be small) or online cartesian mode 7 (`set_position(wait=False)`: each target smoothly replaces the last).
Before anything is sent: the workspace and per-step Cartesian clamp, IK from the last target, then joint limits,
the per-step joint clamp and the workspace again (`collect.kinematics.limit_joint_step`, which the simulated arm
runs too), then a rate limit to `command_hz`. What was sent is returned: it is the recorded action.

Faults keep the state streaming but stop commands until `resume()` (see `collect.rig.Faulted`): a controller
error (in words, `xarm_errors`), the arm stopped from outside the app, a lost or silent link (`read()` raises,
naming the IP). `stop()` needs no lock and works from any thread; `resume()` clears, re-enables and checks.
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from collect.clock import now_ns
from collect.devices import ArmState, DeviceError, Role, Stamp, StreamInfo
from collect.drivers.xarm_errors import RELEASE, describe_code, describe_error, describe_warning
from collect.drivers.xarm_gripper import XArmGripper, XArmGripperConfig
from collect.drivers.xarm_link import (
    STATE_NAMES,
    XArmLink,
    check_ip,
    config_error,
    matrix_to_pose,
    pose_to_matrix,
    probe,
    result_code,
    shared_link,
)
from collect.geometry import transform
from collect.kinematics import (
    DEFAULT_WORKSPACE,
    TCP_OFFSET,
    IKError,
    clamp_tcp_step,
    ik,
    limit_joint_step,
    link_poses,
)

if TYPE_CHECKING:
    from collect.config import BuildContext

__all__ = ["XArm6", "XArm6Config", "XArmGripper", "XArmGripperConfig", "XArmLink", "probe"]

REPORT_HZ = 100.0  # the 'real' report stream's rate
ERROR_POLL_S = 0.1  # how often the controller's error and warning codes are read
REPORT_SILENT_S = 0.25  # no report for this long: commands stop (they would be sent blind)
SILENT_FAULT_S = 1.0  # ... and for this long it is a fault: the rig's emergency stop engages
STOP_WAIT_S = 1.0  # stop() returns after this long even if the SDK's stop is still retrying
LOST_AFTER_TIMEOUTS = 3  # consecutive SDK timeouts (code 3) that count as a lost link
MIN_COMMAND_GAP_S = 1.0 / 250.0  # the controller takes at most 250 commands a second and drops the rest
FRAME_TOLERANCE = (0.005, np.radians(3.0))  # m, rad: beyond this the controller's TCP is another frame
MODES = {"servo": 1, "online-cartesian": 7}
FREE_DRIVE_MODE = 2


@dataclass(frozen=True)
class XArm6Config:
    """A UFACTORY xArm6 on the network (its control box's IP), streamed at a fixed command rate."""

    type: ClassVar[str] = "xarm6"
    ip: str = ""  # the control box's IP address (factory default 192.168.1.xxx, on its label)
    mode: str = "servo"  # "servo" (mode 1, set_servo_angle_j) or "online-cartesian" (mode 7, set_position)
    command_hz: float = 30.0  # commands sent per second at most (the controller takes at most 250)
    max_step_m: float = 0.01  # TCP travel per command at most (servo mode's 10 mm limit)
    max_joint_step_rad: float = 0.05  # joint travel per command at most
    max_joint_speed: float = 1.5  # rad/s; also caps the joint step at max_joint_speed / command_hz
    collision_sensitivity: int = 3  # the controller's collision detection, 0 (off) .. 5 (most sensitive)
    report: str = "real"  # the SDK's report stream: "real" (port 30003, ~100 Hz) is the one fast enough
    connect_timeout_s: float = 2.0  # to reach the controller, and again for its first report
    report_latency_ms: float = 2.0  # controller-to-host delay of a report, taken off its receive time

    def __post_init__(self) -> None:
        check_ip("xarm6", self.ip)
        if self.mode not in MODES:
            raise config_error(f"xarm6: mode = {self.mode!r}: use one of {', '.join(map(repr, MODES))}")
        if not 0 < self.command_hz <= 250:
            raise config_error(
                f"xarm6: command_hz = {self.command_hz}: use 1..250 (the controller drops commands beyond 250 Hz)"
            )
        if not 0 < self.max_step_m <= 0.01:
            raise config_error(
                f"xarm6: max_step_m = {self.max_step_m}: use a positive step of at most 0.01 m (servo mode's limit)"
            )
        if not 0 < self.max_joint_step_rad <= 0.2:
            raise config_error(f"xarm6: max_joint_step_rad = {self.max_joint_step_rad}: use 0 < step <= 0.2")
        if not 0 < self.max_joint_speed <= 3.14:
            raise config_error(
                f"xarm6: max_joint_speed = {self.max_joint_speed}: use 0 < speed <= 3.14 rad/s (the xArm6's limit)"
            )
        if not 0 <= self.collision_sensitivity <= 5:
            raise config_error(f"xarm6: collision_sensitivity = {self.collision_sensitivity}: use 0..5")
        if self.report != "real":
            raise config_error(
                f'xarm6: report = {self.report!r}: only "real" (~100 Hz) is fast enough for teleoperation'
            )
        if self.connect_timeout_s <= 0 or self.report_latency_ms < 0:
            raise config_error("xarm6: connect_timeout_s must be > 0 and report_latency_ms >= 0")

    def build(self, role: Role, ctx: BuildContext) -> XArm6:
        return XArm6(role, self, shared_link(ctx, self.ip, self.connect_timeout_s))


def _angle(rotation: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))


@dataclass(frozen=True, slots=True)
class _Report:
    receive_ns: int
    seq: int
    joints: np.ndarray  # (6,) rad
    pose: np.ndarray  # (6,) the controller's TCP, mm and rad
    state: int
    mode: int


# ---- the arm ---------------------------------------------------------------------------------------------------
class XArm6:
    """The xArm6 (see the module docstring): a 100 Hz state stream, limited commands, faults and the stop."""

    def __init__(self, role: Role, config: XArm6Config, link: XArmLink) -> None:
        self.name = f"xarm6@{config.ip}"
        self.role = role
        self.config = config
        self._link = link
        self._api: Any = None
        self._mode = MODES[config.mode]
        self._period_ns = round(1e9 / config.command_hz)
        # the joint step also bounds joint speed: one step per command period
        self._joint_step = min(config.max_joint_step_rad, config.max_joint_speed / config.command_hz)
        self._cond = threading.Condition()
        self._reports: deque[_Report] = deque(maxlen=32)  # 0.3 s; older ones drop (a seq gap) if unread
        self._latest: _Report | None = None
        self._seq = 0
        self._previous: _Report | None = None
        self._halted = threading.Event()  # our emergency stop: no command goes out until resume()
        self._send_lock = threading.Lock()  # one command at a time; stop() never waits for it
        self._codes_lock = threading.Lock()
        self._error_code = 0
        self._warn_code = 0
        self._generation = 0  # bumped by resume(): error polls started before it are stale
        self._stopper: threading.Thread | None = None  # the software stop in progress, if any
        # held only while the stop thread starts: resume() sees a started stop or none, never one mid-start
        self._stopper_lock = threading.Lock()
        self._fault: str | None = None  # latched until resume(): a controller error, a stop from outside
        self._lost: str | None = None  # the link is gone; only a new open() helps
        self._timeouts = 0
        self._free_drive = False
        self._teach_sensitivity = 3
        self._last_sent: np.ndarray | None = None
        self._next_send_ns = 0
        self._last_send_ns = 0
        self._frame_fix: np.ndarray | None = None  # model TCP -> controller TCP, when they differ
        self._frame_checked = 0
        self._closing = threading.Event()
        self._monitor: threading.Thread | None = None
        self.last_error = ""  # the latest refused command or warning, in words
        self._frame_note = ""  # the controller's TCP is another frame than the model's

    # ---- Device ----------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "arm", REPORT_HZ)]

    def open(self) -> None:
        if self._api is not None:
            return
        self._closing.clear()
        self._lost = self._fault = None
        self._halted.clear()
        api = self._link.acquire(self.name)
        self._api = api
        try:
            api.register_report_callback(
                self._on_report,
                report_cartesian=True,
                report_joints=True,
                report_state=True,
                report_error_code=False,
                report_warn_code=False,
                report_mtable=False,
                report_mtbrake=False,
                report_cmd_num=False,
            )
            api.register_connect_changed_callback(self._on_connect_changed)
            api.register_error_warn_changed_callback(self._on_error_warn)
            self._enable(api, "enable the arm")
            with self._cond:
                if not self._cond.wait_for(lambda: self._latest is not None, self.config.connect_timeout_s):
                    raise DeviceError(
                        f"{self.name}: connected, but no state report arrived within "
                        f"{self.config.connect_timeout_s:g} s on port 30003: check that no firewall blocks "
                        "ports 30000-30003 between this PC and the control box"
                    )
            self._poll_codes(api)
        except BaseException:
            self._detach(api)
            raise
        self._monitor = threading.Thread(target=self._monitor_loop, name=f"{self.name}-monitor", daemon=True)
        self._monitor.start()

    def close(self) -> None:
        api = self._api
        if api is None:
            return
        self._closing.set()
        with self._cond:
            self._cond.notify_all()
        if self._monitor is not None:
            self._monitor.join(timeout=1.0)
            self._monitor = None
        self._detach(api)

    def _detach(self, api: Any) -> None:
        for release, callback in (
            (api.release_report_callback, self._on_report),
            (api.release_connect_changed_callback, self._on_connect_changed),
            (api.release_error_warn_changed_callback, self._on_error_warn),
        ):
            with contextlib.suppress(Exception):
                release(callback)
        self._api = None
        self._link.release()

    # ---- the state stream ------------------------------------------------------------------------------------
    def _on_report(self, data: Any) -> None:
        """The SDK's report thread, ~100 Hz: keep the sample and return at once."""
        receive = now_ns()
        try:
            joints = np.asarray(data["joints"], dtype=float)[:6]
            pose = np.asarray(data["cartesian"], dtype=float)[:6]
            state = int(data.get("state", 0))
        except (KeyError, TypeError, ValueError):
            return  # a malformed report is skipped; silence would show in read()
        if joints.shape != (6,) or pose.shape != (6,):
            return
        api = self._api
        mode = int(getattr(api, "mode", 0) or 0) if api is not None else 0
        with self._cond:
            self._seq += 1
            report = _Report(receive, self._seq, joints, pose, state, mode)
            self._reports.append(report)
            self._latest = report
            self._cond.notify_all()

    def read(self, timeout_s: float = 1.0) -> ArmState:
        if self._api is None:
            raise DeviceError(f"{self.name} is not open; open the rig before reading it")
        with self._cond:
            self._cond.wait_for(
                lambda: bool(self._reports) or self._lost is not None or self._closing.is_set(), timeout_s
            )
            if self._lost is not None:
                raise DeviceError(self._lost)
            if self._closing.is_set():
                raise DeviceError(f"{self.name} was closed")
            if not self._reports:
                api = self._api
                if api is None or not api.connected:
                    self._mark_lost("the SDK reports the connection closed")
                    raise DeviceError(self._lost or self.name)
                raise DeviceError(
                    f"{self.name}: no state report for {timeout_s:.1f} s although connected: check the Ethernet "
                    "cable and switch; commands are held until reports return"
                )
            report = self._reports.popleft()
        return self._state(report)

    def _state(self, report: _Report) -> ArmState:
        previous, self._previous = self._previous, report
        velocities = np.zeros(6)
        if previous is not None and 0 < report.seq - previous.seq <= 20:
            # the controller sends at a steady REPORT_HZ; the host's receive times only add jitter
            velocities = (report.joints - previous.joints) * (REPORT_HZ / (report.seq - previous.seq))
        poses = link_poses(report.joints)
        tcp = poses[6] @ TCP_OFFSET
        if self._frame_checked % 50 == 0:
            self._check_frame(tcp, report.pose)
        self._frame_checked += 1
        stamp = Stamp(
            capture_ns=report.receive_ns - int(self.config.report_latency_ms * 1e6),
            receive_ns=report.receive_ns,
            seq=report.seq,
        )
        return ArmState(
            stamp=stamp,
            joints=report.joints.copy(),
            joint_velocities=velocities,
            tcp_position=tcp[:3, 3].copy(),
            tcp_rotation=tcp[:3, :3].copy(),
            mode=report.mode,
            state=report.state,
            error_code=self._error_code,
            link_poses=poses,
        )

    def _check_frame(self, model_tcp: np.ndarray, controller_pose: np.ndarray) -> None:
        controller_tcp = pose_to_matrix(controller_pose)
        fix = np.linalg.inv(model_tcp) @ controller_tcp
        off_m, off_rad = float(np.linalg.norm(fix[:3, 3])), _angle(fix[:3, :3])
        if off_m <= FRAME_TOLERANCE[0] and off_rad <= FRAME_TOLERANCE[1]:
            self._frame_fix = None
            return
        self._frame_fix = fix
        if not self._frame_note:
            self._frame_note = (
                f"the controller's TCP is {off_m * 1e3:.0f} mm / {np.degrees(off_rad):.0f} deg from the gripper "
                f"TCP this app uses ({TCP_OFFSET[2, 3] * 1e3:.0f} mm past the flange): recorded poses follow the "
                "app's model; set the TCP offset in UFACTORY Studio to the xArm Gripper's so the two agree"
            )

    # ---- faults ----------------------------------------------------------------------------------------------
    def notes(self) -> list[str]:
        """`collect.devices.Noted`: what the operator should know that stops nothing (a controller warning,
        a controller TCP offset other than the gripper's)."""
        out = [self._frame_note] if self._frame_note else []
        if self._warn_code:
            out.append(f"xArm at {self.config.ip}: {describe_warning(self._warn_code)}")
        return out

    def fault(self) -> str | None:
        """Why the arm takes no commands until `resume()` (a controller error, a stop from outside, a silent or
        lost link), in words with what to do; None when it is fine (our own emergency stop is not a fault)."""
        if self._lost is not None or self._fault is not None:
            return self._lost or self._fault
        latest = self._latest
        if self._api is not None and latest is not None:
            silent_s = (now_ns() - latest.receive_ns) / 1e9
            if silent_s > SILENT_FAULT_S:
                return (
                    f"xArm at {self.config.ip}: no state report for {silent_s:.1f} s: check the Ethernet cable "
                    "and switch; nothing is sent meanwhile. Once reports are back, press 'Release emergency stop'"
                )
        return None

    def _mark_lost(self, reason: str) -> None:
        with self._cond:
            if self._lost is None:
                self._lost = (
                    f"{self.name}: lost the connection to the xArm controller at {self.config.ip} ({reason}): "
                    "nothing is sent to the arm any more. Check the Ethernet cable and that the control box is "
                    "on, then restart the app (or the recording)"
                )
            self._cond.notify_all()

    def _on_connect_changed(self, data: Any) -> None:
        if isinstance(data, dict) and data.get("connected") is False and not self._closing.is_set():
            self._mark_lost("the controller closed the connection")

    def _on_error_warn(self, data: Any) -> None:
        if isinstance(data, dict):
            self._set_codes(int(data.get("error_code", 0)), int(data.get("warn_code", 0)), self._generation)

    def _set_codes(self, error: int, warn: int, generation: int) -> None:
        with self._codes_lock:
            if generation != self._generation:
                return  # read before resume() cleared them
            self._error_code, self._warn_code = error, warn
            if error:
                self._fault = f"xArm at {self.config.ip}: {describe_error(error)}"
            if warn:
                self.last_error = describe_warning(warn)

    def _poll_codes(self, api: Any) -> None:
        generation = self._generation
        try:
            ret = api.get_err_warn_code()
        except Exception as e:
            self._mark_lost(f"reading its error codes raised {e!r}")
            return
        code = result_code(ret)
        if code == -1 or not api.connected:
            self._mark_lost("not connected")
        elif code == 3:
            self._timeouts += 1
            if self._timeouts >= LOST_AFTER_TIMEOUTS:
                self._mark_lost(f"{self._timeouts} requests in a row got no reply")
        elif code == 0:
            self._timeouts = 0
            error, warn = (int(v) for v in ret[1][:2])
            self._set_codes(error, warn, generation)

    def _monitor_loop(self) -> None:
        while not self._closing.wait(ERROR_POLL_S):
            api = self._api
            if api is None or self._lost is not None:
                return
            self._poll_codes(api)

    # ---- commands --------------------------------------------------------------------------------------------
    def _refusal(self) -> str | None:
        if self._api is None:
            return f"{self.name} is not open"
        if self._lost is not None:
            return self._lost
        if self._halted.is_set():
            return "the emergency stop is engaged: release it to move the arm"
        if self._fault is not None:
            return self._fault
        latest = self._latest
        if latest is None:
            return "no state from the arm yet"
        age_s = (now_ns() - latest.receive_ns) / 1e9
        if age_s > REPORT_SILENT_S:
            return f"no state report from the arm for {age_s * 1e3:.0f} ms: commands are held, not sent blind"
        return None

    def command_pose(self, tcp_position: np.ndarray, tcp_rotation: np.ndarray) -> np.ndarray | None:
        refusal = self._refusal()
        if refusal is None and self._free_drive:
            refusal = "in free drive the arm follows the operator's hand, not pose commands"
        latest = self._latest
        if refusal is not None or latest is None:
            self.last_error = refusal or "no state"
            return None
        here = latest.joints
        current_tcp = (link_poses(here)[6] @ TCP_OFFSET)[:3, 3]
        target = clamp_tcp_step(current_tcp, tcp_position, max_step_m=self.config.max_step_m)
        seed = self._last_sent if self._last_sent is not None else here
        try:
            joints = ik(transform(np.asarray(tcp_rotation, dtype=float).reshape(3, 3), target), seed)
        except IKError as e:
            self.last_error = f"target pose unreachable: {e}"
            return None
        except ValueError as e:
            self.last_error = f"bad target pose: {e}"
            return None
        return self._send(joints)

    def command_joints(self, joints: np.ndarray) -> np.ndarray | None:
        refusal = self._refusal()
        if refusal is not None:
            self.last_error = refusal
            return None
        q = np.asarray(joints, dtype=float).reshape(6)
        if self._free_drive:
            return q.copy()  # nothing is sent in free drive: the measured joints are the action
        return self._send(q)

    def _send(self, target: np.ndarray) -> np.ndarray | None:
        with self._send_lock:
            now = now_ns()
            if now < self._next_send_ns or now - self._last_send_ns < MIN_COMMAND_GAP_S * 1e9:
                # rate limited: the arm keeps tracking the last target, which stays the action
                return None if self._last_sent is None else self._last_sent.copy()
            latest = self._latest
            api = self._api
            if latest is None or api is None:
                return None
            q = limit_joint_step(
                latest.joints,
                target,
                max_joint_step_rad=self._joint_step,
                max_step_m=self.config.max_step_m,
                workspace=DEFAULT_WORKSPACE,
            )
            refusal = self._refusal()  # a stop may have come in while this command was being worked out
            if refusal is not None or self._free_drive:
                self.last_error = refusal or "in free drive"
                return None
            code = self._transmit(api, q)
            # schedule t0 + k / command_hz, letting a late tick catch up by half a period at most
            self._next_send_ns = max(self._next_send_ns, now - self._period_ns // 2) + self._period_ns
            self._last_send_ns = now
            if code != 0:
                self._on_command_code(api, code)
                return None
            self._timeouts = 0
            self._last_sent = q
            return q.copy()

    def _transmit(self, api: Any, q: np.ndarray) -> int:
        try:
            if self._mode == 1:
                return result_code(api.set_servo_angle_j([float(v) for v in q], is_radian=True))
            tcp = link_poses(q)[6] @ TCP_OFFSET
            if self._frame_fix is not None:
                tcp = tcp @ self._frame_fix  # in the controller's TCP frame
            x, y, z, roll, pitch, yaw = matrix_to_pose(tcp)
            speed_mm_s = self.config.max_step_m * self.config.command_hz * 1000.0
            return result_code(
                api.set_position(
                    x=x,
                    y=y,
                    z=z,
                    roll=roll,
                    pitch=pitch,
                    yaw=yaw,
                    speed=speed_mm_s,
                    mvacc=10.0 * speed_mm_s,
                    is_radian=True,
                    wait=False,
                )
            )
        except Exception as e:
            self._mark_lost(f"sending a command raised {e!r}")
            return -1

    def _on_command_code(self, api: Any, code: int) -> None:
        if code == -1:
            self._mark_lost("not connected")
        elif code == 3:
            self._timeouts += 1
            self.last_error = f"the controller did not answer a command ({describe_code(3)})"
            if self._timeouts >= LOST_AFTER_TIMEOUTS:
                self._mark_lost(f"{self._timeouts} commands in a row got no reply")
        elif code == 1:
            self._poll_codes(api)  # the controller has an error: fetch which
            if self._fault is None:
                self._fault = (
                    f"xArm at {self.config.ip}: the controller reports an error ({describe_code(1)})"
                )
        elif code == 9 and not self._halted.is_set():  # (while halted it is our own stop)
            state = int(getattr(api, "state", 4) or 4)
            self._fault = (
                f"xArm at {self.config.ip}: the arm is not ready to move (state {state}, "
                f"{STATE_NAMES.get(state, 'unknown')}): it was stopped or disabled outside this app (UFACTORY "
                f"Studio, a script, the teach pendant); {RELEASE}"
            )
        else:
            self.last_error = f"the SDK refused the command: {describe_code(code)}"

    # ---- stop, resume, free drive ----------------------------------------------------------------------------
    def stop(self) -> None:
        """Emergency stop (the SDK's software stop, state 4). It never waits for a command in flight (only for
        its own thread to start): safe from any thread, at any time; commands are refused from the first line on."""
        self._halted.set()
        api = self._api
        if api is None or self._lost is not None or not api.connected:
            return  # nothing can be sent; the controller holds the arm where it was
        # the SDK retries set_state(4) until the state reads 4 (3 s at most, and each try may wait for a reply
        # from a dying link): the caller waits a second at most, the stop goes on in its own thread
        stopper = threading.Thread(
            target=self._software_stop, args=(api,), name=f"{self.name}-stop", daemon=True
        )
        with self._stopper_lock:
            stopper.start()
            self._stopper = stopper
        stopper.join(timeout=STOP_WAIT_S)

    def _software_stop(self, api: Any) -> None:
        try:
            api.emergency_stop()
        except Exception as e:
            self.last_error = (
                f"the software emergency stop failed ({e!r}): press the red button on the control box"
            )

    def resume(self) -> None:
        """Clear errors and warnings, enable the motors, set the mode and state 0, then check it took. Raises
        DeviceError saying what the operator must do when the arm stays stopped."""
        api = self._api
        if api is None:
            raise DeviceError(f"{self.name} is not open")
        if self._lost is not None:
            raise DeviceError(self._lost)
        with self._stopper_lock:
            stopper = self._stopper
        if stopper is not None:  # a stop still going on would land after the re-enable and stop the arm again
            stopper.join(timeout=5.0)
            if stopper.is_alive():
                raise DeviceError(
                    f"{self.name}: the emergency stop is still being applied (no reply from the controller): "
                    "check the Ethernet link, then release again"
                )
        with self._send_lock:
            self._enable(api, "re-enable the arm")
            ret = api.get_err_warn_code()
            if result_code(ret) == 0 and int(ret[1][0]) != 0:
                error = int(ret[1][0])
                with self._codes_lock:
                    self._error_code = error
                    self._fault = f"xArm at {self.config.ip}: {describe_error(error)}"
                raise DeviceError(f"{self.name}: cannot re-enable the arm: {describe_error(error)}")
            state = self._wait_ready(api)
            if state >= 4:
                raise DeviceError(
                    f"{self.name}: the arm stays stopped (state {state}) after re-enabling: check the control "
                    "box's emergency stop button and that no other program holds the arm, then release again"
                )
            with self._codes_lock:
                self._generation += 1
                self._error_code = self._warn_code = 0
                self._fault = None
            self._timeouts = 0
            self._last_sent = None
            self._next_send_ns = self._last_send_ns = 0
            self.last_error = ""
            self._halted.clear()

    def _wait_ready(self, api: Any, timeout_s: float = 1.0) -> int:
        deadline = now_ns() + int(timeout_s * 1e9)
        state = 4
        while True:
            ret = api.get_state()
            if result_code(ret) == 0:
                state = int(ret[1])
                if state < 4:
                    return state
            if now_ns() > deadline or self._closing.wait(0.02):
                return state

    def _enable(self, api: Any, what: str) -> None:
        mode = FREE_DRIVE_MODE if self._free_drive else self._mode
        steps: list[tuple[str, Any]] = [
            ("clean_error", api.clean_error),
            ("clean_warn", api.clean_warn),
            ("motion_enable", lambda: api.motion_enable(True)),
            (
                "set_collision_sensitivity",
                lambda: api.set_collision_sensitivity(self.config.collision_sensitivity),
            ),
        ]
        if self._free_drive:
            steps.append(
                ("set_teach_sensitivity", lambda: api.set_teach_sensitivity(self._teach_sensitivity))
            )
        steps += [("set_mode", lambda: api.set_mode(mode)), ("set_state", lambda: api.set_state(0))]
        self._run(steps, what)

    def _run(self, steps: list[tuple[str, Any]], what: str) -> None:
        for step, call in steps:
            code = result_code(call())
            if code != 0:
                if code in (-1, 3):
                    self._mark_lost(f"{step} got {describe_code(code)}")
                raise DeviceError(
                    f"{self.name}: could not {what}: {step} returned {describe_code(code)}; check the control box "
                    "is on and the arm has no error in UFACTORY Studio"
                )

    def free_drive(self, on: bool, *, teach_sensitivity: int = 3) -> None:
        """Joint teaching mode 2: the operator moves the arm by hand, nothing is sent, the measured joints are
        the action. Off returns to the streaming mode. A faulted or stopped arm switches when resumed."""
        api = self._api
        with self._send_lock:
            self._free_drive = on
            self._teach_sensitivity = int(np.clip(teach_sensitivity, 1, 5))
            self._last_sent = None
            self._next_send_ns = self._last_send_ns = 0
            if api is None or self._lost is not None or self._fault is not None or self._halted.is_set():
                return
            steps: list[tuple[str, Any]] = []
            if on:
                steps.append(
                    ("set_teach_sensitivity", lambda: api.set_teach_sensitivity(self._teach_sensitivity))
                )
            mode = FREE_DRIVE_MODE if on else self._mode
            steps += [("set_mode", lambda: api.set_mode(mode)), ("set_state", lambda: api.set_state(0))]
            self._run(steps, "switch to free drive" if on else "leave free drive")
