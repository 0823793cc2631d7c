"""The Record view's session, without a browser: the state machine on the real sim rig and recorder."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from collect.config import TargetTeleopConfig
from collect.devices import ArmState, Stamp
from collect.kinematics import DEFAULT_WORKSPACE
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.session import wait_until_live
from collect.teleop import TargetTeleop
from dataset.episode import read_episode
from web.paths import DataRoot, PathError
from web.record import NotAllowed, RecordSession, Setup, app_rig

SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)


def _wait(predicate: object, timeout_s: float = 10.0, *, tick: RecordSession | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if tick is not None:
            tick.tick()
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError("condition not reached in time")


@pytest.fixture
def session(tmp_path: Path) -> Iterator[RecordSession]:
    setup = Setup(countdown_s=0, operator="ada")
    with RecordSession(DataRoot(tmp_path / "data"), app_rig(seed=3), settings=SETTINGS, setup=setup) as s:
        wait_until_live(s.rig)
        yield s


def test_record_review_keep(session: RecordSession) -> None:
    assert session.claim("tab-a")
    session.start("tab-a")
    assert session.status().state == "recording"
    time.sleep(1.0)
    status = session.status()
    assert status.episode is not None and status.counts["front"] > 10
    session.stop("tab-a")
    review = session.status().review
    assert session.status().state == "review" and review is not None
    assert review.path.is_file() and review.duration_s > 0.9
    assert review.sim_success is False  # nobody picked the chip up
    session.label("tab-a", True, "clean grasp")
    path = session.keep("tab-a")
    status = session.status()
    assert status.state == "idle" and status.review is None and status.episodes_in_set == 1
    sidecar = read_sidecar(path)
    assert sidecar is not None
    assert sidecar["outcome"]["success"] is True and "clean grasp" in sidecar["outcome"]["notes"]
    episode = read_episode(path)
    assert episode.info["operator"] == "ada" and len(episode.streams["front"].capture_ns) > 20


def test_discard_moves_the_episode_to_the_trash(session: RecordSession) -> None:
    session.claim("a")
    session.start("a")
    time.sleep(0.3)
    session.stop("a")
    path = session.discard("a")
    assert not path.exists() and (path.parent / ".trash" / path.name).is_file()
    assert session.status().state == "idle"


def test_only_the_controlling_tab_acts_but_any_tab_stops_the_arm(session: RecordSession) -> None:
    assert session.claim("a") and not session.claim("b")
    for action in (
        lambda: session.start("b"),
        lambda: session.set_gripper("b", 0),
        lambda: session.resume("b"),
    ):
        with pytest.raises(NotAllowed, match="watching"):
            action()
    session.start("a")
    session.emergency_stop("b")
    status = session.status()
    assert status.estopped and status.state == "review" and "emergency stop by b" in status.message.lower()
    assert status.review is not None and "emergency stop" in status.review.notes
    session.keep("a")
    with pytest.raises(NotAllowed, match="emergency stop"):
        session.start("a")
    session.resume("a")
    assert not session.status().estopped
    session.release("a")
    assert session.claim("b") and session.status().controller == "b"
    assert session.claim("a", force=True) and session.status().controller == "a"


def test_actions_outside_their_state_are_refused(session: RecordSession) -> None:
    session.claim("a")
    with pytest.raises(NotAllowed, match="idle"):
        session.stop("a")
    with pytest.raises(NotAllowed, match="idle"):
        session.keep("a")
    session.start("a")
    with pytest.raises(NotAllowed, match="recording"):
        session.start("a")
    with pytest.raises(NotAllowed, match="recording"):
        session.configure("a", task="other")
    session.stop("a")
    with pytest.raises(NotAllowed, match="review"):
        session.start("a")


def test_countdown_then_recording(session: RecordSession) -> None:
    session.claim("a")
    session.configure("a", countdown_s=0.3)
    session.start("a")
    status = session.status()
    assert status.state == "countdown" and 0 < status.countdown_left_s <= 0.3
    _wait(lambda: session.status().state == "recording", 3, tick=session)
    session.stop("a")
    with pytest.raises(NotAllowed):  # the review is pending: configuring waits for keep/discard
        session.configure("a", countdown_s=0)


def test_bad_setup_is_refused_with_what_is_allowed(session: RecordSession) -> None:
    session.claim("a")
    with pytest.raises(PathError, match="not allowed"):
        session.configure("a", recordings="../elsewhere")
    with pytest.raises(PathError):
        session.configure("a", recordings="/etc")
    with pytest.raises(ValueError, match="operator"):
        session.configure("a", operator=" ")
    assert session.status().setup.recordings == "demos"


def test_the_target_drives_the_sim_arm(session: RecordSession) -> None:
    session.claim("a")
    state = session.rig.latest("arm")
    assert isinstance(state, ArmState)
    goal = state.tcp_position + np.array([0.0, 0.05, 0.04])
    session.set_target("a", goal)
    session.set_gripper("a", 300)

    def arrived() -> bool:
        s = session.rig.latest("arm")
        return isinstance(s, ArmState) and float(np.linalg.norm(s.tcp_position - goal)) < 0.005

    _wait(arrived, 5)


def test_a_second_app_on_the_same_recording_set_is_refused(session: RecordSession, tmp_path: Path) -> None:
    with pytest.raises(NotAllowed, match="in use"), RecordSession(DataRoot(tmp_path / "data"), app_rig()):
        pass


def test_autopilot_records_a_successful_demo(session: RecordSession) -> None:
    session.claim("a")
    session.configure("a", autopilot=True)
    session.start("a")
    _wait(lambda: session.teleop is not None and session.teleop.phase == "done", 25, tick=session)
    time.sleep(0.3)  # let the chip settle on the plate
    session.stop("a")
    review = session.status().review
    assert review is not None and review.sim_success is True and review.success is True
    with pytest.raises(NotAllowed, match="watching"):
        session.set_target("b", np.zeros(3))


# ---- the target input on its own --------------------------------------------------------------------------


def _arm(p: np.ndarray) -> ArmState:
    return ArmState(
        stamp=Stamp(0, 0, 0),
        joints=np.zeros(6),
        joint_velocities=np.zeros(6),
        tcp_position=p,
        tcp_rotation=np.diag([1.0, -1.0, -1.0]),
    )


def test_target_teleop_limits_speed_and_clamps_to_the_workspace() -> None:
    config = TargetTeleopConfig(max_speed_m_s=0.3, autopilot=False)
    teleop = TargetTeleop("teleop", config)
    start = np.array([0.35, 0.0, 0.25])
    first = teleop.next_command(_arm(start), None, 0)
    assert first is not None and np.allclose(first.tcp_position, start)  # holds until a target is set
    teleop.set_target(np.array([5.0, 0.0, -1.0]))  # far outside the workspace
    previous = first.tcp_position
    for _ in range(200):
        command = teleop.next_command(_arm(previous), None, 0)
        assert command is not None
        assert np.linalg.norm(command.tcp_position - previous) <= 0.3 / 30 + 1e-9
        previous = command.tcp_position
    assert not DEFAULT_WORKSPACE.violations(previous)
    assert previous[0] == pytest.approx(DEFAULT_WORKSPACE.x_max) and previous[2] == pytest.approx(
        DEFAULT_WORKSPACE.z_min
    )
    with pytest.raises(ValueError, match="simulated"):
        teleop.set_autopilot(True)


def test_target_teleop_turns_at_a_bounded_rate_and_holds() -> None:
    teleop = TargetTeleop("teleop", TargetTeleopConfig(max_rot_speed_rad_s=1.5, autopilot=False))
    p = np.array([0.35, 0.0, 0.25])
    down = np.diag([1.0, -1.0, -1.0])
    teleop.next_command(_arm(p), None, 0)
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    teleop.set_target(p, yaw @ down)
    command = teleop.next_command(_arm(p), None, 0)
    assert command is not None
    angle = np.arccos(np.clip((np.trace(command.tcp_rotation @ down.T) - 1) / 2, -1, 1))
    assert angle == pytest.approx(1.5 / 30, rel=1e-6)
    teleop.hold()
    held = teleop.next_command(_arm(p), None, 0)
    assert held is not None and np.allclose(held.tcp_rotation, command.tcp_rotation)
    teleop.set_gripper(2000)
    assert teleop.target() is not None and teleop.target()[2] == 850  # type: ignore[index]
