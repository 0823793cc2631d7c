"""The RealSense driver against a fake `pyrealsense2` (tests/fakes/pyrealsense2.py): streaming, depth, drops,
timestamp domains, unplugging, wrong serials, USB 2, discovery, intrinsics into the episode, and its config."""

from __future__ import annotations

import json
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as CameraCalibrationMsg
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap.reader import make_reader

from collect.clock import now_ns
from collect.config import (
    ConfigError,
    RigConfig,
    ScriptedTeleopConfig,
    SimArmConfig,
    SimCameraConfig,
    SimGripperConfig,
    SimTactileConfig,
    TargetTeleopConfig,
)
from collect.devices import Calibrated, ColorCamera, DeviceError, Frame, Noted
from collect.drivers.realsense import RealSenseCamera, RealSenseConfig, discover
from collect.geometry import rpy_matrix, transform
from collect.recorder.episode import EpisodeInfo
from collect.recorder.recorder import Recorder, RecorderSettings
from collect.recorder.recover import recover
from collect.rig import Rig
from collect.session import wait_until_live
from collect.sim.render import CameraModel
from dataset.episode import read_episode
from tests.fakes import pyrealsense2 as fake_rs
from tests.waiting import recorded, wait_for

SMALL = {"width": 64, "height": 48}
SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)


@pytest.fixture
def rs(monkeypatch: pytest.MonkeyPatch) -> Iterator[ModuleType]:
    fake_rs.reset()
    monkeypatch.setattr(fake_rs.context, "backend_error", None)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_rs)
    yield fake_rs
    fake_rs.reset()


@pytest.fixture
def camera(rs: ModuleType) -> fake_rs.FakeCamera:
    return fake_rs.plug(fake_rs.FakeCamera("111"))


def _open(**options: object) -> RealSenseCamera:
    cam = RealSenseCamera("front", RealSenseConfig(**{"serial": "111", **SMALL, **options}))  # type: ignore[arg-type]
    cam.open()
    return cam


def _read(cam: RealSenseCamera, n: int) -> list[Frame]:
    return [cam.read(timeout_s=1.0) for _ in range(n)]


def _wall_offset_ns() -> int:
    return time.time_ns() - now_ns()


def test_streams_rgb_frames_at_the_camera_rate_with_capture_times_on_the_host_clock(
    camera: fake_rs.FakeCamera,
) -> None:
    cam = _open()
    try:
        assert isinstance(cam, ColorCamera) and isinstance(cam, Calibrated) and isinstance(cam, Noted)
        frames = _read(cam, 12)
    finally:
        cam.close()
    for f in frames:
        assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.uint8 and f.depth is None
        assert (f.rgb[..., 0] == 200).all() and (f.rgb[..., 2] == 50).all()  # rgb8, not swapped to BGR
    seqs = [f.stamp.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 12))
    captures = np.array([f.stamp.capture_ns for f in frames])
    assert (np.diff(captures) > 0).all()
    assert (len(frames) - 1) / ((captures[-1] - captures[0]) / 1e9) == pytest.approx(30.0, rel=0.02)
    offset = _wall_offset_ns()
    for f in frames:  # global_time (wall clock) mapped onto now_ns(): the true capture instant
        assert abs(f.stamp.capture_ns - (camera.capture_wall_ns[f.stamp.seq] - offset)) < 1_000_000
        assert 0 < f.stamp.receive_ns - f.stamp.capture_ns < 1_000_000_000  # (a loaded test machine is slow)
    assert camera.color_sensor.options[fake_rs.option.auto_exposure_priority] == 0.0  # holds 30 fps
    assert camera.color_sensor.options[fake_rs.option.global_time_enabled] == 1.0
    assert cam.notes() == []


def test_sync_mode_and_exposure_priority_reach_the_sensors(camera: fake_rs.FakeCamera) -> None:
    cam = _open(sync_mode=1, auto_exposure_priority=True)
    cam.close()
    assert camera.depth_sensor.options[fake_rs.option.inter_cam_sync_mode] == 1.0
    assert camera.color_sensor.options[fake_rs.option.auto_exposure_priority] == 1.0
    _open(sync_mode=0).close()  # a camera left in master mode by the last run goes back to free running
    assert camera.depth_sensor.options[fake_rs.option.inter_cam_sync_mode] == 0.0


def test_depth_is_aligned_to_colour_and_in_millimetres(camera: fake_rs.FakeCamera) -> None:
    camera.depth_scale = 0.0001  # 0.1 mm depth units: raw values are ten times the millimetres
    cam = _open(depth=True)
    try:
        assert cam.streams()[0].has_depth
        frames = _read(cam, 3)
    finally:
        cam.close()
    for f in frames:
        assert f.depth is not None and f.depth.dtype == np.uint16 and f.depth.shape == f.rgb.shape[:2]
        np.testing.assert_array_equal(f.depth, fake_rs.depth_mm(64, 48))  # unaligned would be shifted


def test_dropped_frames_are_gaps_in_seq(camera: fake_rs.FakeCamera) -> None:
    cam = _open()
    try:
        before = _read(cam, 3)
        camera.skip_frames(3)
        after = _read(cam, 6)
    finally:
        cam.close()
    frames = before + after
    gaps = np.diff([f.stamp.seq for f in frames])
    assert sorted(gaps.tolist()) == [1] * (len(gaps) - 1) + [4]  # three frames lost, one gap of 4
    at = int(np.argmax(gaps))
    interval = (frames[at + 1].stamp.capture_ns - frames[at].stamp.capture_ns) / 1e6
    assert interval == pytest.approx(4 * 1000 / 30, abs=3.0)


def test_a_fallback_to_system_time_is_reported_once(camera: fake_rs.FakeCamera) -> None:
    cam = _open()
    try:
        _read(cam, 3)
        assert cam.notes() == []
        camera.metadata = False  # kernel UVC metadata gone: the SDK stamps frames when they arrive
        frames = _read(cam, 8)[2:]
        camera.metadata = True
        _read(cam, 5)
    finally:
        cam.close()
    system = [n for n in cam.notes() if "are in system_time" in n]
    assert len(system) == 1
    assert "kernel UVC metadata missing: timestamps are the host's receive time" in system[0]
    assert "front camera (RealSense serial 111)" in system[0]
    assert any("back in global_time" in n for n in cam.notes())
    for f in frames:  # the host's receive time, still on now_ns()'s clock
        assert abs(f.stamp.receive_ns - f.stamp.capture_ns) < 20_000_000


def test_the_hardware_clock_is_mapped_onto_the_host_clock_across_its_wrap(rs: ModuleType) -> None:
    camera = fake_rs.FakeCamera("111")
    camera.global_time_supported = False  # old firmware: frames carry the camera's own clock
    camera.hw_clock_start_ms = 2**32 / 1000 - 150.0  # the 32-bit microsecond counter wraps after 150 ms
    fake_rs.plug(camera)
    cam = _open()
    try:
        frames = _read(cam, 15)
    finally:
        cam.close()
    assert len(cam.notes()) == 1 and "hardware clock" in cam.notes()[0]
    captures = np.array([f.stamp.capture_ns for f in frames])
    assert np.median(np.diff(captures)) / 1e6 == pytest.approx(1000 / 30, abs=1.0)  # no jump at the wrap
    offset = _wall_offset_ns()
    for f in frames[3:]:  # mapped from the fastest arrival: late by about the shortest USB latency (4 ms)
        late_ms = (f.stamp.capture_ns - (camera.capture_wall_ns[f.stamp.seq] - offset)) / 1e6
        assert 0 <= late_ms < 20


def test_an_unplugged_camera_raises_a_device_error_naming_it_and_recovers_when_back(
    camera: fake_rs.FakeCamera,
) -> None:
    cam = _open()
    try:
        _read(cam, 3)
        camera.unplug()
        with pytest.raises(DeviceError, match=r"front camera \(RealSense serial 111\) was disconnected") as e:
            _read(cam, 10)
        assert "USB" in str(e.value)
        with pytest.raises(DeviceError, match="still disconnected; reconnect it"):
            cam.read(timeout_s=0.2)
        camera.replug()
        frames = _read(cam, 3)
    finally:
        cam.close()
    assert frames[0].stamp.seq < 5  # the camera rebooted: its counter started over
    assert any("restarted" in n for n in cam.notes())


def test_a_stalled_stream_is_reported_and_restarted(camera: fake_rs.FakeCamera) -> None:
    cam = _open()
    try:
        _read(cam, 2)
        camera.stall()
        with pytest.raises(DeviceError, match="stopped streaming though it is still connected"):
            _read(cam, 10)
        camera.resume()
        assert len(_read(cam, 2)) == 2
    finally:
        cam.close()


def test_a_wrong_serial_lists_the_connected_cameras(rs: ModuleType) -> None:
    with pytest.raises(DeviceError, match="no RealSense camera is connected") as e:
        _open(serial="999")
    assert "udev" in str(e.value)
    fake_rs.plug(fake_rs.FakeCamera("111"))
    fake_rs.plug(fake_rs.FakeCamera("222", usb="2.1"))
    with pytest.raises(DeviceError) as e:
        _open(serial="999")
    message = str(e.value)
    assert "serial 999) is not connected" in message
    assert (
        "111 (Intel RealSense D455, USB 3.2)" in message and "222 (Intel RealSense D455, USB 2.1)" in message
    )
    assert "devices.front.serial" in message and "vtam doctor" in message


def test_usb2_warns_for_colour_and_refuses_depth(rs: ModuleType) -> None:
    fake_rs.plug(fake_rs.FakeCamera("111", usb="2.1"))
    cam = _open()
    try:
        assert len(_read(cam, 2)) == 2
    finally:
        cam.close()
    assert len(cam.notes()) == 1 and "USB 2.1" in cam.notes()[0] and "USB3 port" in cam.notes()[0]
    with pytest.raises(DeviceError, match="colour \\+ depth 64x48 at 30 fps needs USB3"):
        _open(depth=True)


def test_a_mode_the_camera_does_not_offer_says_what_to_check(camera: fake_rs.FakeCamera) -> None:
    with pytest.raises(DeviceError, match=r"Couldn't resolve requests.*rate_hz"):
        _open(rate_hz=45.0)


def test_a_missing_sdk_says_how_to_install_it(
    camera: fake_rs.FakeCamera, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as when it is not installed
    with pytest.raises(DeviceError, match=r"front camera .*pip install pyrealsense2"):
        _open()
    with pytest.raises(DeviceError, match="pip install pyrealsense2"):
        discover()


def test_discover_lists_each_camera_with_its_problems(
    rs: ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert discover() == []
    fake_rs.plug(fake_rs.FakeCamera("111"))
    fake_rs.plug(fake_rs.FakeCamera("222", usb="2.1", firmware="5.12.7.100"))
    good, bad = sorted(discover(), key=lambda f: f.ident)
    assert (good.kind, good.name, good.ident, good.problems) == ("camera", "Intel RealSense D455", "111", [])
    assert good.details == {
        "firmware": "5.16.0.1",
        "recommended_firmware": "5.16.0.1",
        "usb": "3.2",
        "product_line": "D400",
    }
    assert len(bad.problems) == 2
    assert "USB 2.1" in bad.problems[0] and "USB3" in bad.problems[0]
    assert "firmware 5.12.7.100 is older than 5.16.0.1" in bad.problems[1]
    error = "failed to open usb interface: 0, error: RS2_USB_STATUS_ACCESS"
    monkeypatch.setattr(fake_rs.context, "backend_error", error)
    with pytest.raises(DeviceError, match=r"RS2_USB_STATUS_ACCESS.*udev rules"):
        discover()


def test_intrinsics_and_configured_extrinsics_make_the_camera_calibration(camera: fake_rs.FakeCamera) -> None:
    config = RealSenseConfig(
        serial="111", width=64, height=48, extrinsics_parent="link_base", x_m=1.0, z_m=0.5, yaw_rad=np.pi / 2
    )
    cam = RealSenseCamera("front", config)
    assert cam.calibration() is None  # unknown until the SDK reports it
    cam.open()
    cam.close()
    cal = cam.calibration()
    assert cal is not None
    sdk = camera.intrinsics(64, 48)
    assert (cal.width, cal.height, cal.frame_id) == (64, 48, "front")
    assert pytest.approx((sdk.fx, 0, sdk.ppx, 0, sdk.fy, sdk.ppy, 0, 0, 1)) == cal.K
    assert pytest.approx(tuple(sdk.coeffs)) == cal.D
    assert (cal.distortion_model, cal.vendor_model) == ("plumb_bob", "inverse_brown_conrady")
    assert cal.extrinsics is not None and cal.extrinsics.parent_frame == "link_base"
    np.testing.assert_allclose(
        cal.extrinsics.matrix(), transform(rpy_matrix(0, 0, np.pi / 2), (1, 0, 0.5)), atol=1e-12
    )


def _rig_config(*, teleop: object = None, **front: object) -> RigConfig:
    devices = {
        "front": RealSenseConfig(**{"serial": "111", **SMALL, **front}),  # type: ignore[arg-type]
        "wrist": SimCameraConfig(width=160, height=120),
        "tactile": SimTactileConfig(),
        "arm": SimArmConfig(),
        "gripper": SimGripperConfig(),
        "teleop": teleop or ScriptedTeleopConfig(),
    }
    return RigConfig(name="rs-test", devices=devices)  # type: ignore[arg-type]


def test_each_episode_starts_with_the_camera_calibrations(camera: fake_rs.FakeCamera, tmp_path: Path) -> None:
    config = _rig_config(depth=True, extrinsics_parent="link_base", x_m=1.05, y_m=-0.5, z_m=0.72)
    path = tmp_path / "ep.mcap"
    with Rig(config) as rig, Recorder(rig.streams(), SETTINGS) as recorder:
        rig.subscribe(recorder.sink)
        wait_until_live(rig)
        calibrations = rig.calibrations()
        assert set(calibrations) == {"front", "wrist"}  # the RealSense and the simulated camera
        recorder.start(path, EpisodeInfo(episode_id="e", task="t"), calibrations=calibrations)
        recorded(recorder.counts, {"front": 11})
        result = recorder.stop()
    assert result.counts["front"] > 10
    got: dict[str, list[bytes]] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages():
            got.setdefault(channel.topic, []).append(message.data)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert {"/front/depth", "/front/calibration", "/wrist/calibration", "/front/extrinsics"} <= set(got)
    assert len(got["/front/calibration"]) == len(got["/wrist/calibration"]) == 1
    front = CameraCalibrationMsg()
    front.ParseFromString(got["/front/calibration"][0])
    sdk = camera.intrinsics(64, 48)
    assert (front.frame_id, front.width, front.height, front.distortion_model) == (
        "front",
        64,
        48,
        "plumb_bob",
    )
    assert list(front.K) == pytest.approx([sdk.fx, 0, sdk.ppx, 0, sdk.fy, sdk.ppy, 0, 0, 1])
    assert list(front.D) == pytest.approx(sdk.coeffs) and list(front.P)[3] == 0.0
    wrist = CameraCalibrationMsg()
    wrist.ParseFromString(got["/wrist/calibration"][0])
    model = CameraModel.d455_color(160, 120)  # the simulated camera's renderer
    assert (wrist.width, wrist.height, list(wrist.K)) == (
        160,
        120,
        [model.fx, 0, model.cx, 0, model.fy, model.cy, 0, 0, 1],
    )
    pose = FrameTransform()
    pose.ParseFromString(got["/front/extrinsics"][0])
    assert (pose.parent_frame_id, pose.child_frame_id) == ("link_base", "front")
    assert (pose.translation.x, pose.translation.y, pose.translation.z) == pytest.approx((1.05, -0.5, 0.72))
    assert json.loads(metadata["calibration"]["front"])["vendor_model"] == "inverse_brown_conrady"
    episode = read_episode(path)  # the converter's reader ignores the new topics
    assert len(episode.streams["front"].capture_ns) == result.counts["front"]
    # a crash-truncated copy keeps the calibration: it is written before the first sample
    broken = tmp_path / "broken.mcap"
    shutil.copy(path, broken)
    with broken.open("r+b") as f:
        f.truncate(int(path.stat().st_size * 0.6))
    assert recover(broken).messages_per_channel["/front/calibration"] == 1


def test_an_unplugged_camera_ends_the_episode_which_is_kept_and_marked(
    camera: fake_rs.FakeCamera, tmp_path: Path
) -> None:
    import web.record
    from web.paths import DataRoot

    # the app's own silence threshold (2 s) is longer than the rig's read timeout (1 s), so the device's error,
    # in words, is there when the episode is stopped
    setup = web.record.Setup(countdown_s=0, operator="ada")
    config = _rig_config(teleop=TargetTeleopConfig(autopilot=False))
    with web.record.RecordSession(
        DataRoot(tmp_path / "data"), config, settings=SETTINGS, setup=setup
    ) as session:
        wait_until_live(session.rig)
        assert session.claim("tab")
        session.start("tab")
        wait_for(lambda: session.status().counts.get("front", 0) > 5, 60, tick=session, what="6 front frames")
        camera.unplug()
        wait_for(
            lambda: session.status().state == "review", 60, tick=session, what="the review after the unplug"
        )
        status = session.status()
        review = status.review
        assert review is not None, "the episode did not stop after the camera was unplugged"
        assert review.stop_reason == "device_error"
        assert "no data from front" in review.notes and "RealSense serial 111" in review.notes
        assert "front" in status.errors and "disconnected" in status.errors["front"]
        path = session.keep("tab")
    episode = read_episode(path)
    assert episode.outcome["stop_reason"] == "device_error"
    assert len(episode.streams["front"].capture_ns) > 5


def test_rig_toml_with_a_realsense_camera(tmp_path: Path) -> None:
    def load(front: str) -> RigConfig:
        rig = tmp_path / "rig.toml"
        others = [("wrist", "sim-camera"), ("tactile", "sim-gelsight"), ("arm", "sim-xarm6")]
        tables = "".join(f'[devices.{role}]\ntype = "{kind}"\n' for role, kind in others)
        rig.write_text(f'[devices.front]\ntype = "realsense"\n{front}\n{tables}')
        return RigConfig.from_toml(rig)

    config = load('serial = "111"\ndepth = true\nsync_mode = 1\nextrinsics_parent = "link_base"\nx_m = 1')
    front = config.devices["front"]
    assert isinstance(front, RealSenseConfig) and (front.serial, front.depth, front.sync_mode, front.x_m) == (
        "111",
        True,
        1,
        1.0,
    )
    with pytest.raises(ConfigError, match=r"sync_mode = 5 .*0 default.*1 master.*2 slave.*3 full slave"):
        load('serial = "111"\nsync_mode = 5')
    with pytest.raises(ConfigError, match=r"devices\.front\.depth = 1: expected a bool"):
        load('serial = "111"\ndepth = 1')
    with pytest.raises(ConfigError, match=r"devices\.front\.exposure: unknown option.*serial"):
        load('serial = "111"\nexposure = 3')
    with pytest.raises(ConfigError, match="whole frame rate"):
        load('serial = "111"\nrate_hz = 29.97')
    with pytest.raises(ConfigError, match="extrinsics_parent is empty"):
        load('serial = "111"\nz_m = 0.5')
    with pytest.raises(ConfigError, match="not a frame of the rig"):
        load('serial = "111"\nextrinsics_parent = "table"')
    unset = load("depth = false")  # loads; building the rig says what to do
    with pytest.raises(ConfigError, match=r"devices\.front\.serial is empty.*`vtam doctor` lists"):
        unset.build()


def test_vtam_record_keeps_and_marks_the_episode_a_camera_was_unplugged_in(
    camera: fake_rs.FakeCamera, tmp_path: Path
) -> None:
    """The command-line session stops the episode, keeps it marked, says why, and records no more."""
    from collect.session import SessionPlan, record_episodes

    lines: list[str] = []
    plan = SessionPlan(out=tmp_path / "rec", episodes=3, seconds=8.0, operator="ada")
    timer = threading.Timer(1.5, camera.unplug)
    timer.start()
    try:
        results = record_episodes(
            plan, _rig_config(teleop=TargetTeleopConfig(autopilot=False)), SETTINGS, log=lines.append
        )
    finally:
        timer.cancel()
    (result,) = results  # the session stopped: the next episodes would have no front camera
    assert result.outcome.stop_reason == "device_error"
    assert "no data from front" in result.outcome.notes and "RealSense serial 111" in result.outcome.notes
    assert result.duration_s < 6.0 and result.counts["front"] > 10
    episode = read_episode(result.path)
    assert episode.outcome["stop_reason"] == "device_error"
    assert any(line.startswith("stopping the session") for line in lines)


def test_a_fallback_to_system_time_is_written_into_the_episode(
    camera: fake_rs.FakeCamera, tmp_path: Path
) -> None:
    """Whoever trains on the episode later learns its front timestamps were receive times, not capture times."""
    from collect.session import SessionPlan, record_episodes

    camera.metadata = False  # no kernel UVC metadata from the start: every frame is in system_time
    plan = SessionPlan(out=tmp_path / "rec", episodes=1, seconds=1.5, operator="ada")
    (result,) = record_episodes(plan, _rig_config(), SETTINGS, log=lambda line: None)
    notes = read_episode(result.path).outcome["notes"]
    assert "[front] front camera (RealSense serial 111): frame timestamps are in system_time" in notes
    sidecar = json.loads(result.sidecar.read_text())
    assert sidecar["outcome"]["notes"] == notes
