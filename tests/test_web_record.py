"""The Record view's session, without a browser: the state machine on the real sim rig and recorder."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from collect.config import SimCameraConfig, TargetTeleopConfig
from collect.devices import ArmState, Frame, Stamp
from collect.kinematics import DEFAULT_WORKSPACE
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.session import wait_until_live
from collect.sim.state import TactileContact
from collect.sim.tactile import GelSightRenderer
from collect.tactile_reference import load_reference, reference_paths
from collect.teleop import TargetTeleop
from dataset.episode import read_episode
from dataset.virtual_force import Estimator
from tests.fakes.v4l2 import FakeV4L2
from tests.waiting import recorded, wait_for
from web.live import ForceTracker
from web.paths import DataRoot, PathError
from web.record import NotAllowed, RecordSession, ReferenceStatus, Setup, app_rig

SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)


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
    # frames recorded, not time passed: a loaded host renders the sim's cameras below 30 Hz
    recorded(lambda: session.status().counts, {"front": 33})
    status = session.status()
    assert status.episode is not None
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
    wait_for(lambda: session.status().counts.get("front", 0) > 0, 60, what="a recorded front frame")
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
    wait_for(lambda: session.status().state == "recording", 60, tick=session, what="the recording")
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
    # spaces around a name are not part of it: " demos " is the set this app already holds, not a second lock
    setup = session.configure("a", recordings=" demos ", task=" pick_place_chip ", operator=" ada ")
    assert (setup.recordings, setup.task, setup.operator) == ("demos", "pick_place_chip", "ada")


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

    wait_for(arrived, 60, what="the arm at its goal (within 5 mm)")


def test_a_second_app_on_the_same_recording_set_is_refused(session: RecordSession, tmp_path: Path) -> None:
    with pytest.raises(NotAllowed, match="in use"), RecordSession(DataRoot(tmp_path / "data"), app_rig()):
        pass


def test_autopilot_records_a_successful_demo(session: RecordSession) -> None:
    session.claim("a")
    session.configure("a", autopilot=True)
    session.start("a")
    # no Stop needed: an Autopilot demo ends by itself a second after the sim's verdict
    wait_for(lambda: session.status().state == "review", 60, tick=session, what="the review")
    review = session.status().review
    assert review is not None and review.sim_success is True and review.success is True
    assert session.last_result is not None
    assert "ended 1 s after the sim decided the task (success)" in session.last_result.outcome.notes
    with pytest.raises(NotAllowed, match="watching"):
        session.set_target("b", np.zeros(3))


# ---- the no-contact tactile reference, per recording set ------------------------------------------------------


def test_capturing_the_tactile_reference_obeys_control_and_state(session: RecordSession) -> None:
    assert session.claim("a")
    none = session.status().tactile_reference
    assert none is not None and none.captured_ns is None and "none for this recording set" in none.text
    with pytest.raises(NotAllowed, match="watching"):
        session.capture_tactile_reference("b")
    session.start("a")
    with pytest.raises(NotAllowed, match="recording"):
        session.capture_tactile_reference("a")
    session.stop("a")
    with pytest.raises(NotAllowed, match="review"):
        session.capture_tactile_reference("a")
    session.discard("a")

    (taken,) = session.capture_tactile_reference("a")
    folder = session.data.resolve("recordings", "demos")
    stored = load_reference(folder, "tactile")
    assert stored is not None and stored.device == taken.device == "sim-tactile"
    np.testing.assert_array_equal(stored.rgb, taken.rgb)
    status = session.status()
    ref = status.tactile_reference
    assert ref is not None and ref.captured_ns == taken.captured_ns and ref.text.startswith("taken")
    assert not ref.problems and "tactile reference captured" in status.message
    current = session.tactile_reference()
    assert current is not None and current.captured_ns == taken.captured_ns

    session.start("a")  # every episode from now on carries it
    recorded(lambda: session.status().counts)
    session.stop("a")
    episode = read_episode(session.keep("a"))
    assert episode.tactile_reference is not None
    np.testing.assert_array_equal(episode.tactile_reference, taken.rgb)
    assert "session reference" in episode.metadata["episode"]["extra.tactile_reference"]

    session.configure("a", recordings="other")  # another set has its own (none yet) ...
    other = session.status().tactile_reference
    assert other is not None and other.captured_ns is None and session.tactile_reference() is None
    session.configure("a", recordings="demos")  # ... and coming back finds this one again
    back = session.status().tactile_reference
    assert back is not None and back.captured_ns == taken.captured_ns


def test_a_stale_or_foreign_reference_is_flagged(session: RecordSession) -> None:
    session.claim("a")
    session.capture_tactile_reference("a")
    _, meta = reference_paths(session.data.resolve("recordings", "demos"), "tactile")
    record = json.loads(meta.read_text())

    def reload(**changes: object) -> ReferenceStatus:
        meta.write_text(json.dumps({**record, **changes}))
        session.configure("a", recordings="other")
        session.configure("a", recordings="demos")
        status = session.status().tactile_reference
        assert status is not None
        return status

    stale = reload(captured_ns=record["captured_ns"] - int(6 * 3600e9))
    assert stale.captured_ns is not None and stale.text.startswith("taken 6.0 h ago")  # still used ...
    assert any("6.0 h old" in p and "capture a new one" in p for p in stale.problems)  # ... with a warning
    foreign = reload(device="usb-Arducam_GelSight_Mini_R0B_2BLN-5BR1_2BLN5BR1-video-index0")
    assert foreign.captured_ns is None and session.tactile_reference() is None  # never another sensor's frame
    assert any("another device" in p for p in foreign.problems)


def test_the_live_force_zeroes_on_the_stored_reference() -> None:
    renderer = GelSightRenderer(seed=2)
    rng = np.random.default_rng(0)
    rest = renderer.render(None, rng)
    pressed = renderer.render(TactileContact(1.0, (0.4, 0.0), (0.5, 0.5), 0.15), rng)

    def frame(rgb: np.ndarray) -> Frame:
        return Frame(Stamp(0, 0, 0), rgb)

    tracker = ForceTracker()
    first = tracker.update(frame(pressed))  # no stored reference: zeroed on the first live frame
    assert first is not None and np.abs(first).max() < 1e-3 and tracker.source == "a live frame"
    tracker.use_reference(rest, key=1)
    force = tracker.update(frame(pressed))
    assert force is not None and "stored reference" in tracker.source
    np.testing.assert_allclose(
        force, Estimator(rest, method=tracker.method)(pressed)
    )  # what conversion computes
    assert abs(force[0]) > 0.1
    tracker.use_reference(rest, key=1)  # every tab's refresh says the same: nothing changes
    tracker.rezero()
    live = tracker.update(frame(pressed))
    assert live is not None and np.abs(live).max() < 1e-3 and "re-zeroed" in tracker.source
    tracker.use_reference(rest, key=1)
    assert "re-zeroed" in tracker.source  # still the operator's live zero
    tracker.use_reference(rest, key=2)  # a new reference was captured: back to the stored one
    again = tracker.update(frame(pressed))
    assert again is not None and "stored reference" in tracker.source and abs(again[0]) > 0.1


def test_a_gelsight_unplugged_mid_episode_stops_it_and_says_which(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    v4l2 = FakeV4L2(tmp_path / "v4l").install(monkeypatch)
    camera = v4l2.plug()
    name = v4l2.by_id_name(camera)
    base = app_rig(seed=4)
    small = SimCameraConfig(width=160, height=120)
    rig = replace(base, devices={**base.devices, "front": small, "wrist": small, "tactile": v4l2.config()})
    setup = Setup(countdown_s=0, operator="ada")
    with RecordSession(DataRoot(tmp_path / "data"), rig, settings=SETTINGS, setup=setup) as session:
        wait_until_live(session.rig)
        session.claim("a")
        session.start("a")
        wait_for(lambda: session.status().counts.get("tactile", 0) >= 5, 60, what="5 recorded tactile frames")
        v4l2.unplug(camera)
        wait_for(lambda: session.status().state == "review", 60, tick=session, what="the review")
        review = session.status().review
        assert review is not None and review.stop_reason == "device_error"
        assert "no data from tactile" in review.notes and name in review.notes
        assert "unplugged" in review.notes and "USB cable" in review.notes
        sidecar = read_sidecar(review.path)
        assert sidecar is not None and sidecar["status"] == "complete"  # the episode is kept
        assert len(read_episode(review.path).streams["tactile"].capture_ns) >= 5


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
    teleop.hold()  # the arm holds where it is measured, not where the last command was heading
    held = teleop.next_command(_arm(p + 0.01), None, 0)
    assert (
        held is not None and np.allclose(held.tcp_rotation, down) and np.allclose(held.tcp_position, p + 0.01)
    )
    teleop.set_gripper(2000)
    assert teleop.target() is not None and teleop.target()[2] == 850  # type: ignore[index]
