"""The GelSight Mini driver against a fake of V4L2 + OpenCV (tests/fakes/v4l2.py), and the no-contact
reference calibration stored per recording set, through a real rig, recorder and MCAP episodes."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from collect.config import ConfigError, RigConfig
from collect.devices import DeviceError, Frame, device_notes
from collect.drivers.gelsight import GelSightMini, GelSightMiniConfig, decode_reduction, discover
from collect.recorder.episode import EpisodeInfo, Outcome
from collect.recorder.recorder import Recorder, RecorderSettings
from collect.rig import Rig
from collect.session import SessionPlan, record_episodes, wait_until_live
from collect.tactile_reference import STALE_AFTER_S, load_reference, reference_paths
from dataset.episode import read_episode
from tests.fakes.v4l2 import FakeV4L2

SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
REALSENSE = "usb-Intel_R__RealSense_TM__Depth_Camera_455_213622301234-video-index0"


@pytest.fixture
def v4l2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> FakeV4L2:
    return FakeV4L2(tmp_path / "v4l").install(monkeypatch)


@pytest.fixture
def opened() -> Iterator[list[GelSightMini]]:
    """Drivers a test opened, closed whatever happens."""
    devices: list[GelSightMini] = []
    yield devices
    for d in devices:
        d.close()


def start(v4l2: FakeV4L2, opened: list[GelSightMini], **config: object) -> GelSightMini:
    device = GelSightMini("tactile", v4l2.config(**config))
    device.open()
    opened.append(device)
    return device


def frames(device: GelSightMini, n: int, timeout_s: float = 1.0) -> list[Frame]:
    return [device.read(timeout_s=timeout_s) for _ in range(n)]


# ---- streaming ------------------------------------------------------------------------------------------------
def test_streams_cropped_resized_rgb_at_the_measured_rate(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug(rate_hz=20.0)  # slower than nominal, as on some Linux V4L2 setups
    device = start(v4l2, opened)
    info = device.streams()[0]
    assert (info.kind, info.rate_hz, info.width, info.height) == (
        "tactile",
        25.0,
        320,
        240,
    )  # nominal, not 30

    got = frames(device, 66)  # > 3 s at 20 fps
    rgb = got[-1].rgb
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    gel = camera.gel_rgb(0).astype(int)
    # the output is the gel itself: the housing border cropped away, channels in RGB order
    error = min(np.abs(f.rgb.astype(int) - gel).mean() for f in got[-6:])
    swapped = np.abs(rgb[..., ::-1].astype(int) - gel).mean()
    assert error < 4.0 and swapped > 3 * error
    assert min(rgb[0].mean(), rgb[-1].mean(), rgb[:, 0].mean(), rgb[:, -1].mean()) > 80  # no dark border left
    assert "1/2 scale" in device.settings()["decode"]  # 1280x960 MJPEG decoded at half size

    # seq counts the frames the sensor lost, no more: the fake loses frames only when this (loaded) host falls
    # behind and its buffer queue overflows, which the driver must tell from frames that were only queued
    steps = np.diff([f.stamp.seq for f in got])
    missing = int((steps - 1).sum())
    assert (steps >= 1).all() and abs(missing - camera.lost - device.unread) <= 1, (missing, camera.lost)
    captures = np.array([f.stamp.capture_ns for f in got])
    latency = np.array([f.stamp.receive_ns for f in got]) - captures
    assert (np.diff(captures) > 0).all() and np.median(latency) == 60_000_000  # the fixed latency estimate
    assert (latency >= 60_000_000).all()  # frames queued by the kernel are stamped earlier, never later
    rate = device.measured_rate_hz
    assert rate is not None and rate == pytest.approx(20.0, rel=0.15)
    assert "measured_rate" in device.settings()
    # 20 fps against a nominal 25: the operator is told, with the fix
    (note,) = [n for n in device.notes() if "measured" in n]
    suggested = re.search(r"set rate_hz = (\d+)", note)
    assert "nominal 25" in note and suggested is not None and abs(int(suggested.group(1)) - 20) <= 2
    assert device.entry is not None
    assert device.entry.path in note and device_notes({"tactile": device}) == {"tactile": device.notes()}


def test_reduced_decode_covers_the_output() -> None:
    assert decode_reduction(3280, 2464, crop=0.15, out_width=320, out_height=240) == 4  # the Mini's R0B mode
    assert decode_reduction(1280, 960, crop=0.15, out_width=320, out_height=240) == 2
    assert decode_reduction(640, 480, crop=0.15, out_width=320, out_height=240) == 1
    assert decode_reduction(3280, 2464, crop=0.0, out_width=320, out_height=240) == 8


def test_opencv_decoding_gives_the_same_image(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug()
    device = start(v4l2, opened, fast_decode=False)
    assert device.settings()["decode"] == "decoded by OpenCV"
    rgb = frames(device, 3)[-1].rgb
    assert min(np.abs(rgb.astype(int) - camera.gel_rgb(v).astype(int)).mean() for v in range(6)) < 4.0


# ---- finding it by its by-id name -------------------------------------------------------------------------------
def test_the_capture_node_is_found_by_its_by_id_name(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    v4l2.add_other(REALSENSE)
    camera = v4l2.plug()
    index0, index1 = v4l2.by_id_name(camera, 0), v4l2.by_id_name(camera, 1)
    assert "GelSight_Mini" in index0  # udev writes the space as an underscore: "GelSight Mini" must match it
    device = start(v4l2, opened)
    assert device.ident == index0 and device.entry is not None and device.entry.name == index0
    assert device.entry.node == str((v4l2.by_id / index0).resolve()) != str((v4l2.by_id / index1).resolve())
    by_serial = start(v4l2, opened, device=camera.serial)
    assert by_serial.ident == index0
    by_path = start(v4l2, opened, device=str(v4l2.by_id / index0))
    assert by_path.ident == index0
    with pytest.raises(DeviceError, match=r"metadata node.*video-index0"):
        GelSightMini("tactile", v4l2.config(device=str(v4l2.by_id / index1))).open()


def test_none_found_lists_the_by_id_names_and_what_to_check(v4l2: FakeV4L2) -> None:
    v4l2.add_other(REALSENSE)
    with pytest.raises(DeviceError) as e:
        GelSightMini("tactile", v4l2.config()).open()
    message = str(e.value)
    for needle in ("tactile GelSight Mini", "not found", REALSENSE, "USB cable", "vtam doctor", "video"):
        assert needle in message
    empty = FakeV4L2(v4l2.by_id.parent.parent / "empty")
    with pytest.raises(DeviceError, match="lists no V4L2 camera at all"):
        GelSightMini("tactile", empty.config()).open()


def test_two_sensors_are_ambiguous_until_named_by_serial(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    first = v4l2.plug(serial="2BNN4ZE7")
    second = v4l2.plug(serial="2BLN5BR1", seed=4)
    with pytest.raises(DeviceError) as e:
        GelSightMini("tactile", v4l2.config()).open()
    message = str(e.value)
    assert "2 sensors match" in message and 'device = "2BLN5BR1"' in message  # the first by name
    assert v4l2.by_id_name(first) in message and v4l2.by_id_name(second) in message
    device = start(v4l2, opened, device="2BLN5BR1")
    assert device.ident == v4l2.by_id_name(second)
    rgb = frames(device, 2)[-1].rgb
    assert min(np.abs(rgb.astype(int) - second.gel_rgb(v).astype(int)).mean() for v in range(6)) < 4.0


def test_permission_denied_says_add_the_user_to_the_video_group(v4l2: FakeV4L2) -> None:
    camera = v4l2.plug()
    v4l2.deny(camera)
    with pytest.raises(DeviceError) as e:
        GelSightMini("tactile", v4l2.config()).open()
    message = str(e.value)
    assert "permission denied" in message and "video group" in message and "usermod -aG video" in message
    assert "video0" in message and v4l2.by_id_name(camera) in message
    (found,) = discover(str(v4l2.by_id))
    assert found.details["readable"] == "no" and "video group" in found.problems[0]


def test_discover_lists_each_gelsight_once_with_its_node(v4l2: FakeV4L2) -> None:
    v4l2.add_other(REALSENSE)
    a, b = v4l2.plug(serial="2BNN4ZE7"), v4l2.plug(serial="2BLN5BR1")
    found = discover(str(v4l2.by_id))
    assert [f.ident for f in found] == sorted([v4l2.by_id_name(a), v4l2.by_id_name(b)])
    assert all(f.kind == "tactile" and f.name == "GelSight Mini" and not f.problems for f in found)
    assert {f.details["serial"] for f in found} == {"2BNN4ZE7", "2BLN5BR1"}
    assert all(f.details["node"] == str((v4l2.by_id / f.ident).resolve()) for f in found)
    assert all(f.details["readable"] == "yes" for f in found)
    assert discover(str(v4l2.by_id.parent / "missing")) == []  # a machine without cameras: nothing found


# ---- exposure and white balance ----------------------------------------------------------------------------------
def test_exposure_and_white_balance_are_locked_and_read_back(
    v4l2: FakeV4L2, opened: list[GelSightMini]
) -> None:
    camera = v4l2.plug(settled_exposure=230.0, settled_wb=5100.0)
    device = start(v4l2, opened)
    controls = {p: c.value for p, c in camera.controls.items()}
    assert controls[cv2.CAP_PROP_AUTO_EXPOSURE] == 1 and controls[cv2.CAP_PROP_EXPOSURE] == 230
    assert controls[cv2.CAP_PROP_AUTO_WB] == 0 and controls[cv2.CAP_PROP_WB_TEMPERATURE] == 5100
    settings = device.settings()
    assert settings["exposure"] == "locked at 230" and settings["white_balance"] == "locked at 5100 K"
    assert device.notes() == []
    clamped = start(v4l2, opened, exposure=50_000.0, white_balance=3000.0)
    assert clamped.settings()["exposure"] == "locked at 10000 (asked 50000, the driver clamped it)"
    assert camera.controls[cv2.CAP_PROP_WB_TEMPERATURE].value == 3000


def test_refused_locks_are_reported(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug(missing={cv2.CAP_PROP_AUTO_EXPOSURE}, ignores={cv2.CAP_PROP_AUTO_WB})
    device = start(v4l2, opened)
    notes = device.notes()
    exposure = next(n for n in notes if "exposure could not be locked" in n)
    assert "refused manual mode" in exposure and "lighting drift will show up as false flow" in exposure
    wb = next(n for n in notes if "white balance could not be locked" in n)
    assert "reports mode 1" in wb  # accepted, never applied: caught by reading it back
    assert camera.controls[cv2.CAP_PROP_AUTO_WB].value == 1
    assert device.settings()["exposure"].startswith("not locked")
    assert frames(device, 2)[-1].rgb.shape == (240, 320, 3)  # it still streams


def test_auto_exposure_is_left_alone_when_asked(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug()
    device = start(v4l2, opened, exposure=-1.0, white_balance=-1.0)
    assert camera.controls[cv2.CAP_PROP_AUTO_EXPOSURE].value == 3 and device.notes() == []
    assert device.settings()["exposure"].startswith("auto")


# ---- gaps, stalls, unplugging ------------------------------------------------------------------------------------
def test_a_dropped_frame_gap_advances_seq(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug(drop_at={12: 4})  # the sensor loses 4 frames after the 12th delivered one
    device = start(v4l2, opened, settle_s=0.0)
    steps = np.diff([f.stamp.seq for f in frames(device, 20)])
    assert steps[10] >= 5  # the 12th frame (the 11th read after the warm-up's one) came 5 periods later
    assert (steps >= 1).all() and abs(int((steps - 1).sum()) - camera.lost - device.unread) <= 1  # 4 here


def test_a_host_stall_is_not_counted_as_frames_the_sensor_lost(
    v4l2: FakeV4L2, opened: list[GelSightMini]
) -> None:
    # the reader is away for 10 periods: the kernel queues the 4 oldest frames and loses the ones after them
    camera = v4l2.plug(host_stall_at={12: 0.4})
    device = start(v4l2, opened, settle_s=0.0)
    got = frames(device, 24)
    steps = np.diff([f.stamp.seq for f in got])
    missing = int((steps - 1).sum()) - device.unread
    # not the 9 the gap alone suggests (a loaded machine may blur the estimate by a frame or two)
    assert camera.lost >= 4 and abs(missing - camera.lost) <= 2
    # the queued frames came back to back but are stamped a period apart after the last one before the gap
    captures = np.diff([f.stamp.capture_ns for f in got]) / 1e6
    burst = slice(10, 13)
    assert np.allclose(captures[burst], 40.0, atol=8.0), captures
    assert (np.diff([f.stamp.receive_ns for f in got])[11:13] < 20e6).all()  # they arrived at once


def test_a_stall_times_out_then_streaming_resumes(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    v4l2.plug(stall_at={8: 0.8})
    device = start(v4l2, opened, settle_s=0.0)
    with pytest.raises(DeviceError) as e:
        frames(device, 12, timeout_s=0.3)
    assert "no frame for 0.3 s" in str(e.value) and device.ident in str(e.value)
    after = frames(device, 3, timeout_s=10.0)  # the first read waits out the rest of the stall
    assert after[0].stamp.seq - 7 >= 18  # ~20 frames of the 0.8 s stall counted as missing


def test_unplugged_mid_stream_raises_then_reconnects(v4l2: FakeV4L2, opened: list[GelSightMini]) -> None:
    camera = v4l2.plug(unplug_at=15)
    device = start(v4l2, opened, settle_s=0.0)
    path = device.entry.path if device.entry else ""
    got: list[Frame] = []
    with pytest.raises(DeviceError) as e:
        while True:
            got.append(device.read(timeout_s=1.0))
    message = str(e.value)
    assert "tactile GelSight Mini" in message and path in message
    assert "unplugged" in message and "USB cable" in message
    assert len(got) >= 13
    with pytest.raises(DeviceError, match="stopped streaming"):
        device.read(timeout_s=0.2)  # still gone
    v4l2.replug(camera)  # new /dev/videoN, controls back to auto
    time.sleep(1.0)
    again = device.read(timeout_s=2.0)
    assert again.stamp.seq > got[-1].stamp.seq + 1  # the time it was away counts as dropped frames
    assert camera.controls[cv2.CAP_PROP_AUTO_EXPOSURE].value == 1  # locked again on the new node
    assert any("reconnected 1 time" in n for n in device.notes())


def test_reads_failing_with_the_node_present_end_the_stream(
    v4l2: FakeV4L2, opened: list[GelSightMini]
) -> None:
    v4l2.plug(fail_reads_at=10)
    device = start(v4l2, opened, settle_s=0.0)
    with pytest.raises(DeviceError, match="3 reads in a row failed"):
        frames(device, 20)


def test_a_sensor_another_program_streams_is_named(v4l2: FakeV4L2, monkeypatch: pytest.MonkeyPatch) -> None:
    from collect.drivers import gelsight

    monkeypatch.setattr(gelsight, "FIRST_FRAME_TIMEOUT_S", 0.5)
    camera = v4l2.plug()
    camera.busy = True  # VIDIOC_STREAMON fails: it opens, and no frame ever comes
    with pytest.raises(DeviceError, match=r"no frame came in 0\.5 s; is another program reading it"):
        GelSightMini("tactile", v4l2.config()).open()


# ---- configuration -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"crop": 0.4}, "crop"),
        ({"crop": -0.1}, "crop"),
        ({"width": 32}, "too small"),
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"fourcc": "MJPEG"}, "fourcc"),
        ({"capture_width": 640}, "together"),
        ({"device": " "}, "device"),
    ],
)
def test_bad_config_says_how_to_fix_it(kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        GelSightMiniConfig(**kwargs)  # type: ignore[arg-type]


def rig_toml(tmp_path: Path, v4l2: FakeV4L2, **tactile: object) -> Path:
    options = {"by_id_dir": str(v4l2.by_id), "settle_s": 0.1, **tactile}
    lines = "\n".join(f"{k} = {json.dumps(v)}" for k, v in options.items())
    path = tmp_path / "rig.toml"
    path.write_text(
        'name = "lab-rig"\n'
        '[devices.front]\ntype = "sim-camera"\nwidth = 160\nheight = 120\n'
        '[devices.wrist]\ntype = "sim-camera"\nwidth = 160\nheight = 120\n'
        f'[devices.tactile]\ntype = "gelsight-mini"\n{lines}\n'
        '[devices.arm]\ntype = "sim-xarm6"\n'
        '[devices.gripper]\ntype = "sim-gripper"\n'
        '[devices.teleop]\ntype = "scripted"\n'
    )
    return path


def test_a_rig_toml_gelsight_records_an_mcap_episode(tmp_path: Path, v4l2: FakeV4L2) -> None:
    camera = v4l2.plug()
    config = RigConfig.from_toml(rig_toml(tmp_path, v4l2, device=camera.serial))
    assert isinstance(config.devices["tactile"], GelSightMiniConfig)
    assert config.to_dict()["devices"]["tactile"]["type"] == "gelsight-mini"
    path = tmp_path / "rec" / "ep.mcap"
    with Rig(config) as rig, Recorder(rig.streams(), SETTINGS) as recorder:
        rig.subscribe(recorder.sink)
        wait_until_live(rig)
        recorder.start(path, EpisodeInfo(episode_id="e1", task="pick", rig=config.to_dict()))
        time.sleep(2.0)
        result = recorder.stop(Outcome(success=None))
    stats = next(s for s in result.sync.streams if s.name == "tactile")
    assert stats.nominal_hz == 25.0
    # the frames kept and the ones counted as lost fill the span at the sensor's 25 Hz (a loaded host may fall
    # behind and lose some, and then they are counted, never hidden)
    assert (stats.count - 1 + stats.dropped) / stats.duration_s == pytest.approx(25.0, rel=0.05)
    assert stats.dropped <= camera.lost + 1  # what the sensor really lost
    assert stats.latency_median_ms == pytest.approx(60.0, abs=0.5)
    episode = read_episode(path)
    tactile = episode.streams["tactile"]
    assert len(tactile.capture_ns) == stats.count - stats.recorder_dropped >= 2
    stored = next(
        s for s in json.loads(episode.metadata["sync"]["report"])["streams"] if s["name"] == "tactile"
    )
    assert stored["nominal_hz"] == 25.0 and stored["achieved_hz"] == pytest.approx(stats.achieved_hz)
    assert episode.tactile_reference is None  # nobody calibrated


# ---- the no-contact reference, per recording set ------------------------------------------------------------------
def test_the_reference_is_stored_per_set_and_reused_by_its_episodes(tmp_path: Path, v4l2: FakeV4L2) -> None:
    camera = v4l2.plug()
    config = RigConfig.from_toml(rig_toml(tmp_path, v4l2))
    out = tmp_path / "demos"
    log: list[str] = []

    def record(episodes: int, *, calibrate: bool) -> list[Path]:
        plan = SessionPlan(out=out, episodes=episodes, seconds=1.0, calibrate_tactile=calibrate)
        return [r.path for r in record_episodes(plan, config, SETTINGS, log=log.append)]

    first = record(2, calibrate=True)
    png, meta = reference_paths(out, "tactile")
    assert png.is_file() and meta.is_file()
    record_json = json.loads(meta.read_text())
    assert record_json["device"] == v4l2.by_id_name(camera) and record_json["stats"]["width"] == 320
    stored = load_reference(out, "tactile")
    assert stored is not None and stored.device == v4l2.by_id_name(camera)
    assert any("captured the tactile no-contact reference" in line for line in log)
    for path in first:  # every episode of the session carries the very same frame, losslessly
        episode = read_episode(path)
        assert episode.tactile_reference is not None
        np.testing.assert_array_equal(episode.tactile_reference, stored.rgb)
        assert "session reference" in episode.metadata["episode"]["extra.tactile_reference"]

    log.clear()
    (later,) = record(1, calibrate=False)  # a later session of the same set reuses it
    assert any("using the tactile reference stored with" in line for line in log)
    reused = read_episode(later).tactile_reference
    assert reused is not None and np.array_equal(reused, stored.rgb)

    record_json["captured_ns"] -= int((STALE_AFTER_S + 3600) * 1e9)  # five hours old
    meta.write_text(json.dumps(record_json))
    log.clear()
    (stale,) = record(1, calibrate=False)
    assert any("warning" in line and "h old" in line and "capture a new one" in line for line in log)
    assert read_episode(stale).tactile_reference is not None  # still used, with the warning

    v4l2.unplug(camera)
    other = v4l2.plug(serial="2BLN5BR1", seed=9)  # another sensor on the finger
    log.clear()
    (swapped,) = record(1, calibrate=False)
    assert any("another device" in line and v4l2.by_id_name(other) in line for line in log)
    assert read_episode(swapped).tactile_reference is None  # not another sensor's frame


def test_without_a_session_reference_calibrating_falls_back_to_the_first_frame(
    tmp_path: Path, v4l2: FakeV4L2, monkeypatch: pytest.MonkeyPatch
) -> None:
    from collect import tactile_reference

    def no_frame(*args: object, **kwargs: object) -> Frame:
        raise DeviceError("no new tactile frame within 1.0 s")

    v4l2.plug()
    monkeypatch.setattr(tactile_reference, "capture_frame", no_frame)
    log: list[str] = []
    plan = SessionPlan(out=tmp_path / "demos", episodes=1, seconds=1.0, calibrate_tactile=True)
    (result,) = record_episodes(plan, RigConfig.from_toml(rig_toml(tmp_path, v4l2)), SETTINGS, log=log.append)
    assert any("first tactile frame instead" in line for line in log)
    assert not reference_paths(tmp_path / "demos", "tactile")[1].exists()
    assert read_episode(result.path).tactile_reference is not None  # the episode's own first frame


def test_vtam_record_keeps_and_marks_the_episode_the_sensor_was_unplugged_in(
    tmp_path: Path, v4l2: FakeV4L2
) -> None:
    """Unplugged mid-episode: the episode is kept with what was recorded, marked, the operator is told which
    sensor and what to check, and the session records no more (its next episodes would have no tactile)."""
    import threading

    camera = v4l2.plug()
    lines: list[str] = []
    plan = SessionPlan(out=tmp_path / "rec", episodes=3, seconds=8.0, operator="ada")
    timer = threading.Timer(1.0, v4l2.unplug, args=(camera,))

    def log(line: str) -> None:
        # unplugged 1 s into the first episode, however long the rig took to start
        lines.append(line)
        if "recording" in line and timer.ident is None:
            timer.start()

    try:
        results = record_episodes(plan, RigConfig.from_toml(rig_toml(tmp_path, v4l2)), SETTINGS, log=log)
    finally:
        timer.cancel()
    (result,) = results
    assert result.outcome.stop_reason == "device_error" and result.duration_s < 6.0
    notes = result.outcome.notes
    assert "no data from tactile" in notes and "GelSight Mini" in notes and "unplugged?" in notes
    assert "USB cable" in notes  # what to check
    assert result.counts["tactile"] > 10
    episode = read_episode(result.path)
    assert episode.outcome["stop_reason"] == "device_error"
    assert len(episode.streams["tactile"].capture_ns) == result.counts["tactile"]
    assert any("stopped: device_error" in line and "GelSight Mini" in line for line in lines)
    assert any(line.startswith("stopping the session") for line in lines)
