"""The SpaceMouse teleop input against a fake of pyspacemouse 2.1.0 (tests/fakes/pyspacemouse.py).

The reading thread runs against the fake in real time; the control ticks use a synthetic clock (the driver's
`clock` and `now_ns`), so speeds and timings are exact. "Following" ticks feed the last command back as the
measured pose (an arm that tracks perfectly).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from collect.config import ConfigError, RigConfig
from collect.devices import ArmState, DeviceError, GripperState, Stamp, TeleopCommand
from collect.drivers import spacemouse
from collect.drivers.spacemouse import SpaceMouseConfig, SpaceMouseTeleop
from collect.geometry import rot_z
from collect.kinematics import DEFAULT_WORKSPACE
from collect.rig import Rig
from tests.fakes import pyspacemouse as fake
from tests.waiting import wait_for

DOWN = np.diag([1.0, -1.0, -1.0])  # the tool pointing at the table
START = np.array([0.35, 0.0, 0.25])
TICK_S = 1.0 / 30.0
IDENTITY_MAP = "x,y,z,roll,pitch,yaw"


@pytest.fixture
def sdk(monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    fake.reset()
    monkeypatch.setitem(sys.modules, "pyspacemouse", fake)
    yield fake
    fake.reset()


class Clock:
    def __init__(self) -> None:
        self.ns = 1_700_000_000 * 10**9

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> int:
        self.ns += round(seconds * 1e9)
        return self.ns


def arm_at(p: np.ndarray, r: np.ndarray = DOWN) -> ArmState:
    return ArmState(
        stamp=Stamp(0, 0, 0),
        joints=np.zeros(6),
        joint_velocities=np.zeros(6),
        tcp_position=np.asarray(p, dtype=float),
        tcp_rotation=np.asarray(r, dtype=float),
    )


def grip(target: float) -> GripperState:
    return GripperState(stamp=Stamp(0, 0, 0), position=target, target=target)


def cfg(**options: object) -> SpaceMouseConfig:
    """A config whose input never goes stale by accident: the synthetic ticks run much faster than the fake's
    real-time reports arrive, so a second of synthetic time can pass between two reports."""
    return SpaceMouseConfig(**{"stale_s": 60.0, **options})  # type: ignore[arg-type]


@contextmanager
def opened(config: SpaceMouseConfig, clock: Clock) -> Iterator[SpaceMouseTeleop]:
    teleop = SpaceMouseTeleop("teleop", config, clock=clock, reconnect_interval_s=0.01)
    teleop.open()
    try:
        yield teleop
    finally:
        teleop.close()


def deflect(teleop: SpaceMouseTeleop, hid: fake.FakeHid, **axes: float) -> None:
    """Move the cap and wait until the reading thread has the new state."""
    hid.move(**axes)
    expected = np.array([axes.get(a, 0.0) for a in spacemouse.SDK_AXES])

    def seen() -> bool:
        sample = teleop.latest()
        return sample is not None and np.allclose(sample.axes, expected, atol=1e-9)

    wait_for(seen, 60, what="the first report")


class Driver:
    """Control ticks on the synthetic clock, optionally with an arm that tracks every command."""

    def __init__(self, teleop: SpaceMouseTeleop, clock: Clock, p: np.ndarray = START, r: np.ndarray = DOWN):
        self.teleop, self.clock = teleop, clock
        self.p, self.r = np.asarray(p, dtype=float), np.asarray(r, dtype=float)
        self.gripper: GripperState | None = None

    def tick(self, *, dt: float = TICK_S, follow: bool = True) -> TeleopCommand:
        command = self.teleop.next_command(arm_at(self.p, self.r), self.gripper, self.clock.advance(dt))
        assert command is not None and command.source == "spacemouse"
        if follow:
            self.p, self.r = command.tcp_position, command.tcp_rotation
        return command

    def run(self, seconds: float, **kwargs: bool) -> list[TeleopCommand]:
        return [self.tick(**kwargs) for _ in range(round(seconds / TICK_S))]


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(a @ b.T) - 1.0) / 2.0, -1.0, 1.0)))


# ---- motion ----------------------------------------------------------------------------------------------
def test_noise_below_the_deadband_never_moves_the_target(sdk: object) -> None:
    hid = fake.plug(noise=0.07)  # a hand resting on the cap: below the 0.08 deadband
    clock = Clock()
    with opened(cfg(), clock) as teleop:
        wait_for(lambda: (s := teleop.latest()) is not None and s.seq > 20, 60, what="21 reports")
        drive = Driver(teleop, clock)
        peak = 0.0
        for _ in range(60):
            command = drive.tick()
            sample = teleop.latest()
            assert sample is not None
            peak = max(peak, float(np.max(np.abs(sample.axes))))
            assert np.array_equal(command.tcp_position, START)
            assert np.array_equal(command.tcp_rotation, DOWN)
            assert command.meta["input"] == "idle"
            time.sleep(0.001)  # let noisy reports arrive between ticks
        assert 0.03 < peak < 0.08  # the noise was there, and stayed below the deadband
        assert hid.convention == fake.AxisConvention.HID_Z_UP


def test_full_deflection_for_one_second_moves_max_speed(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(max_speed_m_s=0.1, max_rot_speed_rad_s=0.8), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        deflect(teleop, hid, y=1.0)  # push the cap away: the default map sends it along the base's +x
        drive.run(1.0)
        assert drive.p == pytest.approx(START + np.array([0.1, 0.0, 0.0]), abs=1e-9)

        deflect(teleop, hid, y=0.54)  # (0.54 - 0.08) / 0.92 = half speed: rescaled from the deadband edge
        before = drive.p.copy()
        drive.run(1.0)
        assert drive.p - before == pytest.approx([0.05, 0.0, 0.0], abs=1e-9)

        deflect(teleop, hid, y=0.1)  # just past the deadband: a crawl, not a jump
        before = drive.p.copy()
        drive.run(1.0)
        assert drive.p[0] - before[0] == pytest.approx(0.1 * 0.02 / 0.92, rel=1e-6)

        deflect(teleop, hid, yaw=1.0)  # twist counter-clockwise (seen from above) for 0.5 s
        before = drive.p.copy()
        drive.run(0.5)
        assert drive.r == pytest.approx(rot_z(0.4) @ DOWN, abs=1e-7)  # ticks are whole ns
        assert np.array_equal(drive.p, before)


def test_translations_and_rotations_in_the_base_or_the_tool_frame(sdk: object) -> None:
    hid = fake.plug()
    results = {}
    for frame in ("base", "tool"):
        clock = Clock()
        with opened(cfg(frame=frame, axis_map=IDENTITY_MAP), clock) as teleop:
            drive = Driver(teleop, clock)
            drive.tick()
            deflect(teleop, hid, z=1.0, y=1.0)  # lift and push away
            drive.run(0.5)
            moved = drive.p - START
            deflect(teleop, hid, yaw=1.0)
            drive.run(0.5)
            deflect(teleop, hid)
            results[frame] = (moved, drive.r)
    step = 0.1 * 0.5 / np.sqrt(2)  # the diagonal push is capped at max_speed
    base_moved, base_r = results["base"]
    tool_moved, tool_r = results["tool"]
    assert base_moved == pytest.approx([0.0, step, step], abs=1e-9)
    assert tool_moved == pytest.approx(
        [0.0, -step, -step], abs=1e-9
    )  # the tool's y and z point the other way
    assert base_r == pytest.approx(rot_z(0.4) @ DOWN, abs=1e-7)  # about the base's z
    assert tool_r == pytest.approx(DOWN @ rot_z(0.4), abs=1e-7)  # about the tool's own z


def test_idle_holds_the_pose_and_motion_starts_from_the_measured_one(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(), clock) as teleop:
        drive = Driver(teleop, clock)
        first = drive.tick(follow=False)
        assert np.array_equal(first.tcp_position, START) and np.array_equal(first.tcp_rotation, DOWN)
        drive.p = START + np.array([0.0, 0.0, -0.003])  # the arm sags a little under a load
        for command in drive.run(3.0, follow=False):
            assert np.array_equal(command.tcp_position, START)  # held: neither drifting nor following
            assert np.array_equal(command.tcp_rotation, DOWN)
        deflect(teleop, hid, y=1.0)
        command = drive.tick(follow=False)
        assert command.tcp_position == pytest.approx(drive.p + np.array([0.1 * TICK_S, 0.0, 0.0]), abs=1e-9)
        deflect(teleop, hid)  # released: the target stops where it is
        held = drive.tick(follow=False).tcp_position
        assert all(np.array_equal(c.tcp_position, held) for c in drive.run(1.0, follow=False))


def test_target_is_clamped_to_the_workspace(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    near_edge = np.array([DEFAULT_WORKSPACE.x_max - 0.01, 0.0, 0.25])
    with opened(cfg(), clock) as teleop:
        drive = Driver(teleop, clock, p=near_edge)
        drive.tick()
        deflect(teleop, hid, y=1.0, z=-1.0)  # push away and down, toward the far edge and the table
        for command in drive.run(4.0):
            assert DEFAULT_WORKSPACE.contains(command.tcp_position)
        assert drive.p[0] == pytest.approx(DEFAULT_WORKSPACE.x_max)
        assert drive.p[2] == pytest.approx(DEFAULT_WORKSPACE.z_min)

        deflect(teleop, hid)  # an arm found below the table clearance walks back in, one bounded step a tick
        teleop.hold()
        drive.p = np.array([0.4, 0.0, DEFAULT_WORKSPACE.z_min - 0.02])
        previous = drive.p
        for command in drive.run(1.0):
            assert np.linalg.norm(command.tcp_position - previous) <= 0.1 * 2 / 30 + 1e-12
            previous = command.tcp_position
        assert drive.p[2] == pytest.approx(DEFAULT_WORKSPACE.z_min)


def test_the_step_per_tick_is_bounded(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    config = cfg(max_speed_m_s=0.1, max_rot_speed_rad_s=0.8)
    with opened(config, clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        deflect(teleop, hid, x=1.0, y=1.0, z=1.0, roll=1.0, pitch=1.0, yaw=1.0)
        steps, turns = [], []
        for dt in [TICK_S] * 5 + [0.5, 2.0, 10.0] + [TICK_S] * 3:  # a stalled loop must not jump
            p, r = drive.p, drive.r
            command = drive.tick(dt=dt)
            steps.append(float(np.linalg.norm(command.tcp_position - p)))
            turns.append(angle_between(command.tcp_rotation, r))
    assert max(steps) <= 0.1 * 2 / 30 + 1e-12 and max(turns) <= 0.8 * 2 / 30 + 1e-9
    assert steps[0] == pytest.approx(0.1 / 30)  # a full diagonal deflection is no faster than max_speed
    assert turns[0] == pytest.approx(0.8 / 30)


def test_a_blocked_arm_does_not_build_up_a_target(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        deflect(teleop, hid, y=1.0)
        commands = drive.run(2.0, follow=False)  # the arm never moves
        assert np.linalg.norm(commands[-1].tcp_position - START) <= 0.03 + 0.1 / 30 + 1e-12


def test_a_stalled_link_holds_the_arm(sdk: object) -> None:
    hid = fake.plug("SpaceMouseWireless")
    clock = Clock()
    with opened(cfg(stale_s=0.05), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        deflect(teleop, hid, y=1.0)
        assert drive.tick().meta["input"] == "active"
        hid.silent = True  # the receiver lost the cap mid-push: the last report says "full speed"
        time.sleep(0.02)
        drive.tick()
        commands = drive.run(0.5)
        assert commands[-1].meta["input"] == "stale"
        assert np.array_equal(commands[-1].tcp_position, commands[-2].tcp_position)
        hid.silent = False
        wait_for(
            lambda: (s := teleop.latest()) is not None and s.receive_ns == clock(),
            60,
            what="a report stamped by the injected clock",
        )
        assert drive.tick().meta["input"] == "active"


# ---- gripper -----------------------------------------------------------------------------------------------
def test_held_buttons_close_and_open_the_gripper_at_gripper_speed(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(gripper_mode="hold", gripper_speed=600.0), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.gripper = grip(850.0)
        assert drive.tick().gripper == 850.0
        hid.press(0)  # LEFT closes
        wait_for(
            lambda: (s := teleop.latest()) is not None and s.buttons[0] == 1, 60, what="button 0 pressed"
        )
        assert drive.run(0.5)[-1].gripper == pytest.approx(850.0 - 300.0)
        hid.let_go(0)
        wait_for(
            lambda: (s := teleop.latest()) is not None and s.buttons[0] == 0, 60, what="button 0 released"
        )
        assert drive.run(0.5)[-1].gripper == pytest.approx(550.0)  # released: it stays
        hid.press(1)  # RIGHT opens, up to fully open
        wait_for(
            lambda: (s := teleop.latest()) is not None and s.buttons[1] == 1, 60, what="button 1 pressed"
        )
        assert drive.run(1.0)[-1].gripper == 850.0


def test_fixed_and_toggle_buttons_and_clicks_between_ticks(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()

    def clicked(teleop: SpaceMouseTeleop, button: int, count: int) -> None:
        hid.click(button)  # pressed and released before the next tick
        wait_for(
            lambda: (s := teleop.latest()) is not None and s.presses[button] == count,
            60,
            what=f"{count} presses of button {button}",
        )

    with opened(cfg(gripper_mode="fixed", gripper_closed=120.0), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.gripper = grip(850.0)
        drive.tick()
        clicked(teleop, 0, 1)
        assert drive.tick().gripper == 120.0
        clicked(teleop, 1, 1)
        assert drive.tick().gripper == 850.0
    with opened(cfg(gripper_mode="toggle"), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.gripper = grip(850.0)
        drive.tick()
        clicked(teleop, 0, 1)
        assert drive.tick().gripper == 0.0
        assert drive.tick().gripper == 0.0
        clicked(teleop, 0, 2)
        assert drive.tick().gripper == 850.0


def test_a_device_without_the_configured_buttons_is_refused(sdk: object) -> None:
    fake.plug("SpaceMouseUSB")  # no buttons at all
    with pytest.raises(DeviceError, match=r'has 0 button.*gripper_mode = "none"'):
        SpaceMouseTeleop("teleop", SpaceMouseConfig()).open()
    clock = Clock()
    with opened(cfg(gripper_mode="none"), clock) as teleop:  # the gripper then comes from another control
        drive = Driver(teleop, clock)
        drive.gripper = grip(850.0)
        assert drive.tick().gripper == 850.0
        teleop.set_gripper(300.0)
        assert drive.tick().gripper == 300.0


# ---- opening and losing the device ------------------------------------------------------------------------
def test_missing_device_or_permission_on_open_names_the_fix(
    sdk: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    def open_error(**config: str) -> str:
        with pytest.raises(DeviceError) as info:
            SpaceMouseTeleop("teleop", SpaceMouseConfig(**config)).open()  # type: ignore[arg-type]
        return str(info.value)

    message = open_error()
    assert "SpaceMouse not found" in message and "plugged in" in message and "256f" in message
    assert "udev" in message and "usermod" in message

    fake.plug("SpaceMouseCompact", "/dev/hidraw0")
    message = open_error(device="SpaceNavigator")
    assert "SpaceMouse SpaceNavigator not found" in message
    assert "SpaceMouseCompact at /dev/hidraw0" in message and "devices.teleop.device" in message
    assert "SpaceMouse /dev/hidraw7 not found" in open_error(device="/dev/hidraw7")

    fake.reset()
    fake.plug("SpaceMouseCompact", "/dev/hidraw3", readable=False)  # no udev rule: hid_open_path fails
    message = open_error()
    assert "SpaceMouse SpaceMouseCompact at /dev/hidraw3 failed to open" in message
    assert "99-spacemouse.rules" in message and "plugdev" in message

    fake.hidapi_missing = True
    assert "libhidapi-hidraw0" in open_error()

    monkeypatch.setitem(sys.modules, "pyspacemouse", None)  # the package is not installed
    assert "pip install pyspacemouse" in open_error()


def test_open_by_hidraw_path_picks_that_device(sdk: object) -> None:
    first = fake.plug("SpaceMouseCompact", "/dev/hidraw0")
    second = fake.plug("SpaceMouseCompact", "/dev/hidraw4")
    teleop = SpaceMouseTeleop("teleop", SpaceMouseConfig(device="/dev/hidraw4"))
    teleop.open()
    try:
        assert (first.opened, second.opened) == (0, 1)
        assert second.convention == fake.AxisConvention.HID_Z_UP
        assert teleop.name == "SpaceMouse SpaceMouseCompact at /dev/hidraw4"
    finally:
        teleop.close()


def test_unplugged_mid_teleop_raises_and_a_replug_resumes_after_hold(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        deflect(teleop, hid, y=1.0)
        drive.run(0.2)
        hid.unplug()

        def raises() -> bool:
            try:
                drive.tick()
            except DeviceError:
                return True
            return False

        wait_for(raises, 60, what="the read error to reach the teleop")
        with pytest.raises(
            DeviceError, match=r"SpaceMouse SpaceMouseCompact at /dev/hidraw0 was lost.*cable"
        ):
            drive.tick()
        teleop.hold()  # the operator clears the stop while it is still unplugged: still refused
        with pytest.raises(DeviceError):
            drive.tick()
        hid.replug()
        wait_for(lambda: hid.opened == 2, 60, what="the device reopened")
        with pytest.raises(DeviceError):  # reconnected, but only the operator resumes teleop
            drive.tick()
        teleop.hold()
        before = drive.p.copy()
        assert np.array_equal(drive.tick().tcp_position, before)
        deflect(teleop, hid, y=1.0)
        assert drive.tick().tcp_position[0] > before[0]


def test_without_reconnect_a_lost_device_stays_lost(sdk: object) -> None:
    hid = fake.plug()
    clock = Clock()
    with opened(cfg(reconnect=False), clock) as teleop:
        drive = Driver(teleop, clock)
        drive.tick()
        hid.unplug()
        wait_for(
            lambda: teleop._thread is not None and not teleop._thread.is_alive(),
            60,
            what="the reader thread to end",
        )
        hid.replug()
        teleop.hold()
        with pytest.raises(DeviceError, match="was lost"):
            drive.tick()
        assert hid.opened == 1


def test_unplugging_it_emergency_stops_the_sim_arm_in_a_rig(sdk: object) -> None:
    hid = fake.plug()
    config = RigConfig(devices={**RigConfig().devices, "teleop": SpaceMouseConfig()})
    with Rig(config) as rig:

        def arm() -> ArmState:
            state = rig.latest("arm")
            assert isinstance(state, ArmState)
            return state

        wait_for(
            lambda: isinstance(rig.latest("teleop"), TeleopCommand), 60, what="a teleop command on the rig"
        )
        start = arm().tcp_position.copy()
        hid.move(y=1.0)  # push away: the arm moves along +x
        wait_for(lambda: arm().tcp_position[0] > start[0] + 0.01, 60, what="the arm 1 cm along x")
        hid.unplug()
        wait_for(lambda: rig.stopped, 60, what="the rig stopped")
        assert "SpaceMouse SpaceMouseCompact at /dev/hidraw0 was lost" in rig.errors["teleop"]
        assert "the arm was stopped" in rig.errors["teleop"]
        wait_for(
            lambda: arm().state == 4, 60, what="the arm halted (state 4)"
        )  # the sim arm reports itself halted


# ---- discovery and configuration --------------------------------------------------------------------------
def test_discover_lists_3dconnexion_devices_and_their_problems(
    sdk: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert spacemouse.discover() == []
    fake.plug("SpaceMouseCompact", "/dev/hidraw0")
    fake.plug("SpaceNavigator", "/dev/hidraw5")
    fake.plug("future", "/dev/hidraw6", vendor_id=0x256F, product_id=0xC6FF, product="SpaceMouse Future")
    fake.plug("mouse", "/dev/hidraw1", vendor_id=0x046D, product_id=0xC077, product="USB Optical Mouse")
    monkeypatch.setattr(spacemouse.os, "access", lambda path, mode: path != "/dev/hidraw5")
    found = {f.ident: f for f in spacemouse.discover()}
    assert set(found) == {"/dev/hidraw0", "/dev/hidraw5", "256f:c6ff"}
    compact = found["/dev/hidraw0"]
    assert (compact.kind, compact.name, compact.problems) == ("spacemouse", "SpaceMouseCompact", [])
    assert compact.details == {"usb_id": "256f:c635", "buttons": "0 LEFT, 1 RIGHT"}
    assert len(found["/dev/hidraw5"].problems) == 1 and "udev" in found["/dev/hidraw5"].problems[0]
    assert "no spec for 256f:c6ff" in found["256f:c6ff"].problems[0]
    fake.hidapi_missing = True
    with pytest.raises(DeviceError, match="apt-get install libhidapi-hidraw0"):
        spacemouse.discover()


RIG_TOML = """
name = "lab"
[devices.front]
type = "sim-camera"
[devices.wrist]
type = "sim-camera"
[devices.tactile]
type = "sim-gelsight"
[devices.arm]
type = "sim-xarm6"
[devices.gripper]
type = "sim-gripper"
[devices.teleop]
type = "spacemouse"
"""


def test_rig_toml_with_a_spacemouse(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(
        RIG_TOML + 'device = "/dev/hidraw3"\ndeadband = 0.1\nframe = "tool"\nmax_speed_m_s = 0.2\n'
        'axis_map = "-y,x,z,-pitch,roll,yaw"\ngripper_mode = "toggle"\nstale_s = 1\n'
    )
    config = RigConfig.from_toml(path)
    assert config.devices["teleop"] == SpaceMouseConfig(
        device="/dev/hidraw3",
        deadband=0.1,
        frame="tool",
        max_speed_m_s=0.2,
        axis_map="-y,x,z,-pitch,roll,yaw",
        gripper_mode="toggle",
        stale_s=1.0,
    )
    assert isinstance(config.build()["teleop"], SpaceMouseTeleop)  # built without touching the SDK
    assert config.to_dict()["devices"]["teleop"]["type"] == "spacemouse"

    for extra, problem in (
        ('frame = "world"', r'devices\.teleop.*frame = .world.: choose "base".*"tool"'),
        ('axis_map = "x,y,z"', r"axis_map.*6 comma-separated"),
        ('axis_map = "x,y,roll,z,pitch,yaw"', r"axis_map.*must be a translation axis"),
        ('axis_map = "x,x,z,roll,pitch,yaw"', r"axis_map.*once"),
        ("deadband = 0.95", "deadband"),
        ('gripper_mode = "squeeze"', r"gripper_mode.*hold, fixed, toggle, none"),
        ("open_button = 0", r"open_button.*differ"),
        ("max_speed_m_s = 0", "max_speed_m_s"),
        ("stale_s = -1.0", "stale_s"),
        ("deadbnd = 0.1", "unknown option"),
        ('deadband = "0.1"', "expected a float"),
    ):
        path.write_text(RIG_TOML + extra + "\n")
        with pytest.raises(ConfigError, match=problem):
            RigConfig.from_toml(path)
