"""The xArm6 + gripper drivers and the free-drive input, against a fake of xarm-python-sdk (tests/fakes/xarm_sdk.py)."""

from __future__ import annotations

import itertools
import re
import socket
import threading
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from mcap.reader import make_reader

from collect.config import BuildContext, ConfigError, RigConfig
from collect.devices import ArmState, DeviceError
from collect.drivers import xarm as driver
from collect.drivers import xarm_link
from collect.drivers.xarm import XArm6, XArm6Config, XArmGripper, XArmGripperConfig, XArmLink, probe
from collect.free_drive import FreeDriveTeleop, FreeDriveTeleopConfig
from collect.geometry import rpy_matrix
from collect.kinematics import (
    DEFAULT_WORKSPACE,
    HOME_JOINTS,
    JOINT_LIMITS,
    clamp_tcp_step,
    limit_joint_step,
    tcp_pose,
)
from tests.fakes import xarm_sdk
from tests.fakes.xarm_sdk import FakeController
from tests.waiting import wait_for

IP = "127.0.0.1"
ENABLE = [
    "clean_error",
    "clean_warn",
    "motion_enable",
    "set_collision_sensitivity",
    "set_mode(1)",
    "set_state(0)",
]


@pytest.fixture
def sdk(monkeypatch: pytest.MonkeyPatch) -> Iterator[ModuleType]:
    """The fake SDK, imported as `xarm` for the test's duration."""
    xarm_sdk.install(monkeypatch)
    yield xarm_sdk
    xarm_sdk.reset()


@pytest.fixture
def box(sdk: ModuleType, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeController]:
    """The control box at IP: the fake controller, with real sockets for the driver's reachability check."""
    ports = sdk.ControlBoxPorts()
    monkeypatch.setattr(xarm_link, "CONTROL_PORT", ports.command_port)
    monkeypatch.setattr(xarm_link, "REPORT_PORT", ports.report_port)
    yield sdk.controller(IP)
    ports.close()


def make_arm(**overrides: object) -> XArm6:
    config = XArm6Config(ip=IP, connect_timeout_s=1.0, **overrides)  # type: ignore[arg-type]
    return XArm6("arm", config, XArmLink(IP, connect_timeout_s=1.0))


@pytest.fixture
def arm(box: FakeController) -> Iterator[XArm6]:
    device = make_arm()
    device.open()
    yield device
    device.close()


def returns(call: Callable[[], object], what: str, timeout_s: float = 30.0) -> None:
    """`call` returns (run in a thread; a call still blocked after `timeout_s` fails the test, naming `what`)."""
    caller = threading.Thread(target=call, daemon=True)
    caller.start()
    caller.join(timeout_s)
    assert not caller.is_alive(), f"{what}: still blocked after {timeout_s:g} s"


def latest(arm: XArm6) -> ArmState:
    """The newest sample (the stream queues the ones nobody read yet)."""
    state = arm.read()
    while arm._reports:
        state = arm.read()
    return state


def fresh(arm: XArm6) -> np.ndarray:
    return latest(arm).joints


# ---- connect, state ------------------------------------------------------------------------------------------
def test_open_connects_once_with_the_real_report_and_enables_servo_mode(
    sdk: ModuleType, arm: XArm6, box
) -> None:
    (api,) = sdk.INSTANCES
    assert api.kwargs.get("report_type") == "real" and api.default_is_radian is True
    assert box.calls[: len(ENABLE)] == ENABLE
    assert box.mode == 1 and box.state < 4 and box.enabled and box.collision_sensitivity == 3
    assert arm.fault() is None


def test_state_streams_at_100hz_in_metres_and_a_rotation_matrix(arm: XArm6, box: FakeController) -> None:
    sent_before = box.reports
    states = [arm.read() for _ in range(60)]
    sent = box.reports - sent_before
    # every report the controller sent is a sample, in order (the fake sends at 100 Hz unless starved of CPU)
    assert all(b.stamp.seq == a.stamp.seq + 1 for a, b in itertools.pairwise(states))
    assert 58 <= sent <= 62
    receive = np.array([s.stamp.receive_ns for s in states])
    assert 30 < (len(receive) - 1) / ((receive[-1] - receive[0]) / 1e9) < 130
    s = states[-1]
    assert s.stamp.receive_ns - s.stamp.capture_ns == 2_000_000  # the report's known latency
    np.testing.assert_allclose(s.joints, box.joints[:6], atol=1e-9)
    # the controller's own pose (mm, rpy) agrees with the model's TCP when its TCP offset is the gripper's
    x, y, z, roll, pitch, yaw = box.pose()
    np.testing.assert_allclose(s.tcp_position, np.array([x, y, z]) / 1000.0, atol=1e-6)
    np.testing.assert_allclose(s.tcp_rotation, rpy_matrix(roll, pitch, yaw), atol=1e-9)
    np.testing.assert_allclose(s.tcp_rotation @ s.tcp_rotation.T, np.eye(3), atol=1e-9)
    assert s.mode == 1 and s.error_code == 0 and s.link_poses is not None and len(s.link_poses) == 7
    assert arm.notes() == []


def test_a_controller_with_another_tcp_offset_is_noted_and_mode_7_speaks_its_frame(
    box: FakeController,
) -> None:
    box.tcp_offset_m = 0.0  # TCP left at the flange in UFACTORY Studio
    arm = make_arm(mode="online-cartesian")
    arm.open()
    try:
        state = arm.read()
        np.testing.assert_allclose(state.tcp_position, tcp_pose(state.joints)[:3, 3], atol=1e-9)
        (note,) = arm.notes()
        assert "TCP offset" in note and "172 mm" in note
        target = state.tcp_position + np.array([0.005, 0.0, 0.0])
        sent = arm.command_pose(target, state.tcp_rotation)
        assert sent is not None and box.mode == 7
        (command,) = box.motion_commands("set_position")
        flange = driver.pose_to_matrix(command.values)  # what the controller was told: its (flange) frame
        np.testing.assert_allclose((flange @ driver.TCP_OFFSET)[:3, 3], tcp_pose(sent)[:3, 3], atol=1e-6)
        assert command.kwargs["wait"] is False
    finally:
        arm.close()


# ---- limits before sending -----------------------------------------------------------------------------------
def test_an_oversized_cartesian_step_is_clamped_before_it_is_sent(arm: XArm6, box: FakeController) -> None:
    here = fresh(arm)
    p, r = tcp_pose(here)[:3, 3], tcp_pose(here)[:3, :3]
    sent = arm.command_pose(p + np.array([0.2, 0.0, -0.1]), r)
    assert sent is not None
    (command,) = box.motion_commands()
    np.testing.assert_allclose(command.values, sent)
    assert np.linalg.norm(tcp_pose(sent)[:3, 3] - p) <= 0.01 + 1e-6
    assert np.max(np.abs(sent - here)) <= 0.05 + 1e-9


def test_an_oversized_joint_step_is_clamped_along_the_same_direction(box: FakeController) -> None:
    arm = make_arm(max_joint_step_rad=0.1, max_joint_speed=0.6)  # 0.6 rad/s at 30 Hz: 0.02 rad per command
    arm.open()
    try:
        here = fresh(arm)
        delta = np.array([0.5, -0.25, 0.0, 0.0, 0.0, 0.0])
        sent = arm.command_joints(here + delta)
        assert sent is not None
        np.testing.assert_allclose(box.motion_commands()[0].values, sent)
        step = sent - here
        assert np.max(np.abs(step)) == pytest.approx(0.02, abs=1e-9)
        np.testing.assert_allclose(step / np.linalg.norm(step), delta / np.linalg.norm(delta), atol=1e-9)
    finally:
        arm.close()


def test_joint_limits_and_the_workspace_hold_over_a_stream_of_commands(box: FakeController) -> None:
    arm = make_arm(command_hz=100.0)
    arm.open()
    try:
        here = fresh(arm)
        floor = DEFAULT_WORKSPACE.z_min
        beyond = here.copy()
        beyond[2] = 1.0  # J3 past its 0.192 rad limit: on the way the TCP would leave the workspace
        for _ in range(40):
            arm.command_joints(beyond)
            time.sleep(0.01)
        by_joints = [c.values for c in box.motion_commands()]
        assert by_joints[-1][2] > here[2] + 0.1  # it went some of the way
        assert all(
            DEFAULT_WORKSPACE.contains(tcp_pose(q)[:3, 3]) for q in by_joints
        )  # and stopped at the edge

        start = fresh(arm)
        below_table = tcp_pose(start)[:3, 3] + np.array([0.0, 0.0, -0.5])

        def push_down() -> bool:  # one command toward below the table; True once the arm is at the floor
            arm.command_pose(below_table, tcp_pose(start)[:3, :3])
            time.sleep(0.01)
            return bool(tcp_pose(box.joints[:6])[2, 3] < floor + 0.002)

        wait_for(push_down, timeout_s=60.0)
        for _ in range(20):  # and keep pushing
            push_down()
        for q in [c.values for c in box.motion_commands()]:
            assert np.all(q >= JOINT_LIMITS[:, 0]) and np.all(q <= JOINT_LIMITS[:, 1])
            assert tcp_pose(q)[2, 3] >= floor - 1e-4  # never below the table clearance
    finally:
        arm.close()


def test_sending_is_rate_limited_to_command_hz(box: FakeController) -> None:
    arm = make_arm(command_hz=20.0)
    arm.open()
    try:
        here = fresh(arm)
        results = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            results.append(arm.command_joints(here))
            time.sleep(0.001)
        times = np.array([c.t for c in box.motion_commands()])
        assert len(results) > 3 * len(times)  # called far faster than it sent
        assert 12 <= len(times) <= 22, len(times)  # 20 a second (fewer only if this machine is swamped)
        assert np.min(np.diff(times)) > 0.5 / 20.0 - 0.005  # a late tick catches up by half a period at most
        assert all(r is not None for r in results)  # skipped ticks return the target the arm still tracks
    finally:
        arm.close()


def test_the_shared_clamps_bring_an_arm_outside_the_workspace_back() -> None:
    above = np.array([0.35, 0.0, 0.75])  # above the ceiling: the operator lifted it there by hand
    p = clamp_tcp_step(above, np.array([0.35, 0.0, 0.75]), max_step_m=0.01)
    np.testing.assert_allclose(p, [0.35, 0.0, 0.74])
    q = limit_joint_step(HOME_JOINTS, HOME_JOINTS)
    np.testing.assert_array_equal(q, HOME_JOINTS)
    near = HOME_JOINTS.copy()
    near[2] = JOINT_LIMITS[2, 1] - 0.01
    past = near.copy()
    past[2] = 1.0
    assert limit_joint_step(near, past, workspace=None)[2] == JOINT_LIMITS[2, 1]  # clipped at the limit


# ---- controller errors, stop, resume -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("code", "words"),
    [
        (22, "hitting itself"),
        (23, "joint reached its angle limit"),
        (24, "faster than its limit"),
        (31, "collision detected"),
        (35, "safety boundary"),
        (37, "abnormal motion in free drive"),
        (60, "servo-mode TCP speed limit"),
    ],
)
def test_controller_errors_surface_in_words_and_block_commands_until_resume(
    arm: XArm6, box: FakeController, code: int, words: str
) -> None:
    box.inject_error(code)
    wait_for(lambda: arm.fault() is not None)
    fault = arm.fault()
    assert fault is not None and f"controller error {code}" in fault and words in fault and IP in fault
    assert "Release emergency stop" in fault
    state = latest(arm)  # the state keeps streaming
    assert state.error_code == code and state.state == 4 and state.mode == 0
    sent_before = len(box.motion_commands())
    assert arm.command_joints(state.joints) is None
    assert arm.command_pose(state.tcp_position, state.tcp_rotation) is None
    assert len(box.motion_commands()) == sent_before  # nothing went out
    del box.calls[:]
    arm.resume()
    assert box.calls[: len(ENABLE)] == ENABLE
    assert arm.fault() is None and box.mode == 1 and box.state < 4
    assert latest(arm).error_code == 0
    assert arm.command_joints(fresh(arm)) is not None


def test_a_controller_warning_is_a_note_in_words_and_stops_nothing(arm: XArm6, box: FakeController) -> None:
    with box.lock:
        box.warn_code = 11  # the controller's command cache is full
    wait_for(lambda: any("controller warning 11" in n for n in arm.notes()))
    (note,) = arm.notes()
    assert "commands arrive faster than the controller runs them" in note and IP in note
    assert arm.fault() is None and arm.command_joints(fresh(arm)) is not None


def test_resume_with_the_red_button_pressed_says_to_release_it(arm: XArm6, box: FakeController) -> None:
    box.press_estop()
    wait_for(lambda: arm.fault() is not None)
    assert "red emergency stop button" in (arm.fault() or "")
    with pytest.raises(DeviceError, match="release the red emergency stop button"):
        arm.resume()
    assert arm.command_joints(fresh(arm)) is None
    box.release_estop()
    arm.resume()
    assert arm.fault() is None and arm.command_joints(fresh(arm)) is not None


def test_a_stop_from_outside_the_app_is_a_fault_until_resume(arm: XArm6, box: FakeController) -> None:
    box.state = 4  # UFACTORY Studio stopped the arm
    assert arm.command_joints(fresh(arm)) is None
    assert "stopped or disabled outside this app" in (arm.fault() or "")
    arm.resume()
    assert arm.command_joints(fresh(arm)) is not None


def test_emergency_stop_from_another_thread_while_a_command_is_in_flight(
    arm: XArm6, box: FakeController
) -> None:
    here = fresh(arm)
    box.command_gate = threading.Event()  # the command stays in flight until the gate opens
    result: list[object] = []
    sender = threading.Thread(target=lambda: result.append(arm.command_joints(here)))
    sender.start()
    wait_for(lambda: len(box.motion_commands()) == 1, what="the command in flight")
    returns(arm.stop, "the emergency stop, with a command in flight")  # not blocked behind the command
    assert len(box.emergency_stops) == 1 and sender.is_alive()
    box.command_gate.set()
    sender.join()
    box.command_gate = None
    assert box.state == 4
    assert arm.command_joints(here) is None and arm.command_pose(np.zeros(3), np.eye(3)) is None
    assert len(box.motion_commands()) == 1
    assert arm.fault() is None  # our own stop is not a fault
    arm.resume()
    assert arm.command_joints(fresh(arm)) is not None


def test_a_release_while_the_stop_thread_is_starting_waits_for_that_stop(
    arm: XArm6, box: FakeController, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The rig's fault handler stops the arm while the operator releases the stop: resume() must see the stop
    thread started (and wait for it), never one that is still being started."""
    entered, go = threading.Event(), threading.Event()

    class SlowStart(threading.Thread):
        def start(self) -> None:
            if self.name.endswith("-stop"):
                entered.set()
                go.wait(5.0)
            super().start()

    monkeypatch.setattr(
        driver, "threading", types.SimpleNamespace(**{**vars(threading), "Thread": SlowStart})
    )
    stopper = threading.Thread(target=arm.stop)
    stopper.start()
    assert entered.wait(5.0)
    errors: list[BaseException] = []

    def release() -> None:
        try:
            arm.resume()
        except BaseException as e:
            errors.append(e)

    releaser = threading.Thread(target=release)
    releaser.start()
    time.sleep(0.1)  # let it run into the stop being started
    go.set()
    stopper.join(5.0)
    releaser.join(5.0)
    assert errors == [] and len(box.emergency_stops) == 1
    assert box.state < 4 and arm.command_joints(fresh(arm)) is not None  # released after the stop landed


def test_losing_the_link_stops_sending_and_read_names_the_ip(arm: XArm6, box: FakeController) -> None:
    arm.read()
    box.unplug()
    with pytest.raises(DeviceError) as error:
        for _ in range(300):
            arm.read(timeout_s=0.5)
    assert IP in str(error.value) and "Ethernet cable" in str(error.value)
    assert arm.fault() is not None
    assert arm.command_joints(HOME_JOINTS) is None
    returns(arm.stop, "the emergency stop on a dead link")  # nothing to send to; it must not hang
    with pytest.raises(DeviceError, match=IP):
        arm.resume()


def test_a_silent_link_holds_commands_then_counts_as_lost(arm: XArm6, box: FakeController) -> None:
    arm.read()
    box.go_silent()
    time.sleep(driver.REPORT_SILENT_S + 0.05)
    assert arm.command_joints(HOME_JOINTS) is None and "no state report" in arm.last_error
    wait_for(lambda: arm.fault() is not None)  # silent for a second, or three polls timed out
    with pytest.raises(DeviceError, match=IP):
        while True:
            arm.read(timeout_s=0.2)


# ---- the gripper ---------------------------------------------------------------------------------------------
def test_the_gripper_shares_the_arms_connection_and_polls_in_its_own_loop(
    sdk: ModuleType, box: FakeController
) -> None:
    box.gripper_delay_s = 0.03
    ctx = BuildContext(seed=0)
    arm = XArm6Config(ip=IP).build("arm", ctx)
    gripper = XArmGripperConfig(ip=IP, rate_hz=10.0).build("gripper", ctx)
    assert isinstance(arm, XArm6) and isinstance(gripper, XArmGripper)
    assert arm._link is gripper._link
    arm.open()
    gripper.open()
    try:
        assert len(sdk.INSTANCES) == 1
        assert box.gripper_enabled and box.gripper_mode == 0 and box.gripper_speed == 5000.0
        box.modbus_gate = threading.Event()  # every Modbus round trip waits until the gate opens
        returns(lambda: gripper.command(200.0), "a gripper command while Modbus is busy")  # never waits on it
        box.modbus_gate.set()
        box.modbus_gate = None
        samples = [gripper.read(timeout_s=1.0) for _ in range(12)]
        stamps = np.array([s.stamp.receive_ns for s in samples])
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        assert 5 < rate < 12  # 10 Hz (less only if this machine is starved of CPU)
        assert all(s.stamp.capture_ns < s.stamp.receive_ns for s in samples)
        assert samples[-1].target == 200.0 and samples[-1].position < 850.0
        assert len(box.gripper_commands) == 1  # the target is sent once, not every tick
        assert box.gripper_commands[0][1]["wait"] is False
        arm.read()  # the arm streams meanwhile
    finally:
        gripper.close()
        assert sdk.INSTANCES[0].connected  # the arm still holds the link
        arm.close()
    assert not sdk.INSTANCES[0].connected


def test_a_gripper_fault_is_named_and_the_gripper_re_enabled(box: FakeController) -> None:
    gripper = XArmGripper("gripper", XArmGripperConfig(ip=IP), XArmLink(IP))
    gripper.open()
    try:
        gripper.read()
        box.gripper_error = 23
        with pytest.raises(DeviceError, match="Gripper Large Motor Position Deviation"):
            for _ in range(100):
                gripper.read()
        wait_for(lambda: box.gripper_error == 0)  # cleared and re-enabled, as UFACTORY advises
        gripper.read()
    finally:
        gripper.close()


# ---- free drive ----------------------------------------------------------------------------------------------
def test_free_drive_records_hand_moved_joints_and_drives_the_gripper_apart(
    arm: XArm6, box: FakeController
) -> None:
    teleop = FreeDriveTeleopConfig(teach_sensitivity=4).build("teleop", BuildContext(seed=0))
    assert isinstance(teleop, FreeDriveTeleop)
    teleop.bind(arm)
    assert box.mode == 2 and box.teach_sensitivity == 4
    moved = HOME_JOINTS + np.array([0.2, -0.1, 0.05, 0.0, 0.1, -0.3])
    assert box.hand_move(moved)
    wait_for(lambda: np.allclose(arm.read().joints, moved))
    state = arm.read()
    teleop.set_gripper(120.0)
    command = teleop.next_command(state, None, state.stamp.receive_ns)
    assert command is not None and command.gripper == 120.0
    assert command.joints is not None
    np.testing.assert_allclose(command.joints, moved)
    sent = arm.command_joints(command.joints)
    assert sent is not None
    np.testing.assert_allclose(sent, moved)  # the action is the measured joints
    assert arm.command_pose(state.tcp_position, state.tcp_rotation) is None
    assert box.motion_commands() == []  # nothing is sent in free drive
    arm.stop()  # the stop still works, and resume returns to free drive
    assert box.state == 4
    arm.resume()
    assert box.mode == 2
    teleop.close()
    assert box.mode == 1


# ---- vtam doctor ---------------------------------------------------------------------------------------------
def test_probe_of_an_absent_arm_fails_fast_with_what_to_check() -> None:
    closed = socket.socket()
    closed.bind((IP, 0))
    port = closed.getsockname()[1]
    closed.close()  # nothing listens there
    found = probe(IP, timeout_s=0.5, port=port)  # (how fast it gives up: bench, not here)
    assert found.kind == "arm" and found.ident == IP
    (problem,) = found.problems
    assert "cannot reach" in problem and "IP" in problem and "cable" in problem and "subnet" in problem


def test_another_device_at_the_ip_is_told_apart_quickly(
    sdk: ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    ports = sdk.ControlBoxPorts(reporting=False)  # accepts connections, sends nothing: not a control box
    monkeypatch.setattr(xarm_link, "CONTROL_PORT", ports.command_port)
    monkeypatch.setattr(xarm_link, "REPORT_PORT", ports.report_port)
    try:
        (problem,) = probe(IP, timeout_s=0.3).problems
        assert "not the xArm's control box" in problem and "check the IP" in problem
        with pytest.raises(DeviceError, match="not the xArm's control box"):
            make_arm().open()
        assert sdk.INSTANCES == []  # the SDK was never asked to connect
    finally:
        ports.close()


def test_probe_reports_firmware_mode_and_errors_in_words(box: FakeController) -> None:
    box.inject_error(31)
    found = probe(IP, timeout_s=0.5)
    assert found.details["firmware"] == box.version
    assert found.details["state"].startswith("4") and found.details["error"] == "31"
    assert "mode" in found.details
    assert len(found.problems) == 1 and "collision" in found.problems[0]


# ---- configuration and a whole rig ---------------------------------------------------------------------------
def test_configs_refuse_what_cannot_work(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"192\.168\.1\."):
        XArm6Config()
    for bad in (
        {"mode": "velocity"},
        {"command_hz": 300.0},
        {"max_step_m": 0.05},
        {"collision_sensitivity": 9},
    ):
        with pytest.raises(ConfigError, match="xarm6"):
            XArm6Config(ip=IP, **bad)
    with pytest.raises(ConfigError, match="teach_sensitivity"):
        FreeDriveTeleopConfig(teach_sensitivity=0)
    path = tmp_path / "rig.toml"
    path.write_text('[devices.front]\ntype = "sim-camera"\n[devices.arm]\ntype = "xarm6"\n')
    with pytest.raises(ConfigError, match=r"devices\.arm: xarm6: ip is not set"):
        RigConfig.from_toml(path)


RIG_TOML = """
name = "xarm-bench"
[devices.front]
type = "sim-camera"
width = 160
height = 120
[devices.wrist]
type = "sim-camera"
width = 160
height = 120
[devices.tactile]
type = "sim-gelsight"
[devices.arm]
type = "xarm6"
ip = "127.0.0.1"
[devices.gripper]
type = "xarm-gripper"
ip = "127.0.0.1"
[devices.teleop]
type = "scripted"
"""


def test_a_rig_toml_with_the_xarm_records_an_mcap_episode(
    sdk: ModuleType, box: FakeController, tmp_path: Path
) -> None:
    from collect.recorder.recorder import RecorderSettings
    from collect.session import SessionPlan, record_episodes

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML)
    rig = RigConfig.from_toml(path)
    (result,) = record_episodes(
        SessionPlan(out=tmp_path / "rec", seconds=1.5),
        rig,
        RecorderSettings(min_free_bytes=1 << 26),
        log=lambda _line: None,
    )
    assert len(sdk.INSTANCES) == 1 and not sdk.INSTANCES[0].connected  # one link, closed with the rig
    assert box.calls[: len(ENABLE)] == ENABLE and "set_gripper_enable" in box.calls
    with result.path.open("rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    for topic in ("/arm/state", "/gripper/state", "/teleop/command", "/front/image"):
        assert topic in topics
    assert topics.count("/arm/state") > 100  # ~100 Hz for 1.5 s
    sent = [c.values for c in box.motion_commands()]
    assert len(sent) > 20
    assert all(np.all(q >= JOINT_LIMITS[:, 0]) and np.all(q <= JOINT_LIMITS[:, 1]) for q in sent)


def test_a_rig_with_the_free_drive_input_binds_it_to_the_arm(box: FakeController, tmp_path: Path) -> None:
    from collect.rig import Rig

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.replace('type = "scripted"', 'type = "free-drive"\nteach_sensitivity = 2'))
    with Rig(RigConfig.from_toml(path)) as rig:
        assert box.mode == 2 and box.teach_sensitivity == 2
        teleop = rig.devices["teleop"]
        assert isinstance(teleop, FreeDriveTeleop)
        teleop.set_gripper(300.0)
        wait_for(lambda: rig.latest("teleop") is not None and box.gripper_target == 300.0, timeout_s=60.0)
        command = rig.latest("teleop")
        assert command is not None and command.sent_joints is not None  # type: ignore[union-attr]
        assert box.motion_commands() == []
        box.inject_error(22)  # a fault engages the rig's emergency stop, with the arm's words beside it
        wait_for(lambda: rig.stopped and "controller error 22" in rig.errors.get("arm", ""))
        rig.resume()
        assert not rig.stopped and box.mode == 2
    assert box.mode == 1  # the input released the arm when the rig closed


def test_the_simulated_arm_has_free_drive_too() -> None:
    from collect.config import SimArmConfig
    from collect.sim.devices import SimArm
    from collect.sim.world import SimWorld

    world = SimWorld(seed=0)
    arm = SimArm("arm", SimArmConfig(), world)
    world.step_for_test(0.1)
    teleop = FreeDriveTeleop("teleop", FreeDriveTeleopConfig())
    teleop.bind(arm)
    held = world.snapshot().joints.copy()
    target = held + 0.2
    action = arm.command_joints(target)
    assert action is not None
    np.testing.assert_allclose(action, target)  # returned as the action, not sent
    assert arm.command_pose(np.array([0.4, 0.0, 0.2]), np.eye(3)) is None
    np.testing.assert_allclose(world.step_for_test(0.5).joints, held, atol=1e-12)  # it holds its pose
    teleop.close()
    assert arm.command_joints(target) is not None
    assert not np.allclose(world.step_for_test(0.5).joints, held)


def test_the_app_drives_the_free_drive_gripper_and_shows_an_arm_fault(
    box: FakeController, tmp_path: Path
) -> None:
    from collect.recorder.recorder import RecorderSettings
    from collect.session import wait_until_live
    from web.paths import DataRoot
    from web.record import RecordSession, Setup

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.replace('type = "scripted"', 'type = "free-drive"'))
    settings = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
    setup = Setup(countdown_s=0, operator="ada")
    with RecordSession(
        DataRoot(tmp_path / "data"), RigConfig.from_toml(path), settings=settings, setup=setup
    ) as s:
        wait_until_live(s.rig)
        assert s.claim("tab")
        s.set_gripper("tab", 100.0)  # the app's slider reaches the free-drive input's gripper control
        wait_for(lambda: box.gripper_target == 100.0)
        box.inject_error(31)
        wait_for(lambda: s.status().estopped and "collision" in s.status().errors.get("arm", ""))
        s.resume("tab")  # 'Release emergency stop' re-enables the arm
        status = s.status()
        assert not status.estopped and box.state < 4 and box.mode == 2


def test_the_apps_target_input_drives_the_real_arm_within_the_same_limits(
    box: FakeController, tmp_path: Path
) -> None:
    """The gizmo's target, dragged 30 cm away at once, reaches the controller only as clamped small steps."""
    from collect.rig import Rig
    from collect.teleop import TargetTeleop

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.replace('type = "scripted"', 'type = "target"\nautopilot = false'))
    config = RigConfig.from_toml(path)
    arm_config = config.devices["arm"]
    assert isinstance(arm_config, XArm6Config)
    with Rig(config) as rig:
        teleop = rig.devices["teleop"]
        assert isinstance(teleop, TargetTeleop)
        wait_for(lambda: isinstance(rig.latest("arm"), ArmState))
        start = rig.latest("arm")
        assert isinstance(start, ArmState)
        goal = start.tcp_position + np.array([0.0, 0.3, 0.0])
        teleop.set_target(goal, start.tcp_rotation)
        wait_for(lambda: len(box.motion_commands()) > 25, timeout_s=60.0)
    sent = [c.values for c in box.motion_commands()]
    tcp = np.array([tcp_pose(q)[:3, 3] for q in sent])
    assert np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1)) <= arm_config.max_step_m + 1e-6
    assert np.max(np.abs(np.diff(np.array(sent), axis=0))) <= arm_config.max_joint_step_rad + 1e-9
    assert tcp[-1][1] - tcp[0][1] > 0.05  # and it did move toward the target
    assert all(DEFAULT_WORKSPACE.contains(p) for p in tcp)


def test_an_arm_fault_while_recording_ends_the_episode_kept_and_marked(
    box: FakeController, tmp_path: Path
) -> None:
    from collect.recorder.recorder import RecorderSettings
    from collect.session import wait_until_live
    from dataset.episode import read_episode
    from web.paths import DataRoot
    from web.record import RecordSession, Setup

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.replace('type = "scripted"', 'type = "target"\nautopilot = false'))
    settings = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
    with RecordSession(
        DataRoot(tmp_path / "data"), RigConfig.from_toml(path), settings=settings, setup=Setup(countdown_s=0)
    ) as s:
        wait_until_live(s.rig)
        assert s.claim("tab")
        s.start("tab")
        wait_for(lambda: s.status().counts.get("arm", 0) > 20)
        box.inject_error(31)  # collision current: the controller stops the arm, the rig engages its stop

        def reviewed() -> bool:
            s.tick()
            return s.status().state == "review"

        wait_for(reviewed, timeout_s=60.0)
        review = s.status().review
        assert review is not None and review.stop_reason == "device_error"
        assert "the rig stopped the arm" in review.notes and "collision" in review.notes.lower()
        episode = s.keep("tab")
    assert read_episode(episode).outcome["stop_reason"] == "device_error"


def test_vtam_record_keeps_and_marks_the_episode_the_arm_link_was_lost_in(
    box: FakeController, tmp_path: Path
) -> None:
    """The Ethernet cable pulled mid-episode: the rig stops streaming at the arm, the episode is kept and marked
    with the controller's IP and what to check, and the session records no more."""
    from collect.recorder.recorder import RecorderSettings
    from collect.session import SessionPlan, record_episodes
    from dataset.episode import read_episode

    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML)
    lines: list[str] = []
    timer = threading.Timer(1.0, box.unplug)

    def log(line: str) -> None:
        # the cable pulled 1 s into the first episode, however long the rig took to start
        lines.append(line)
        if "recording" in line and timer.ident is None:
            timer.start()

    try:
        results = record_episodes(
            SessionPlan(out=tmp_path / "rec", episodes=3, seconds=8.0),
            RigConfig.from_toml(path),
            RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20),
            log=log,
        )
    finally:
        timer.cancel()
    (result,) = results
    assert result.outcome.stop_reason == "device_error" and result.duration_s < 6.0
    notes = result.outcome.notes
    # the gripper shares the arm's link: whichever stream the session or the recorder finds silent first is named
    assert re.search(r"no data from (arm|gripper)", notes), notes
    assert f"controller at {IP}" in notes and "Ethernet cable" in notes
    assert result.counts["arm"] > 50  # ~100 Hz until the link went
    assert len(box.motion_commands()) > 10  # the scripted operator drove it until then
    assert read_episode(result.path).outcome["stop_reason"] == "device_error"
    assert any(line.startswith("stopping the session") for line in lines)
