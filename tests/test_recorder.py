"""The recorder writes real MCAP files that read back exactly (no mocks of mcap)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from collect.clock import now_ns
from collect.devices import ArmState, Frame, GripperState, Sample, Stamp, StreamInfo, TeleopCommand
from collect.geometry import matrix_to_quat_xyzw
from collect.kinematics import HOME_JOINTS, link_poses, tcp_pose
from collect.recorder.episode import EpisodeInfo, Outcome, read_sidecar
from collect.recorder.messages import decode_image
from collect.recorder.recorder import Recorder, RecorderError, RecorderSettings
from collect.recorder.recover import is_complete

STREAMS = [
    StreamInfo("front", "image", 30.0, width=64, height=48),
    StreamInfo("tactile", "tactile", 25.0, width=32, height=24),
    StreamInfo("arm", "arm", 100.0),
    StreamInfo("gripper", "gripper", 30.0),
    StreamInfo("teleop", "teleop", 30.0),
]


def image(k: int, h: int, w: int) -> np.ndarray:
    """Smooth, distinct images (JPEG keeps them close to the original)."""
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    channels = [np.sin(2 * x + 0.1 * k), np.cos(3 * y - 0.05 * k), np.sin(x + y + 0.2 * k)]
    return (127.5 + 100 * np.stack(channels, axis=-1)).astype(np.uint8)


def feed(recorder: Recorder, n: int, t0: int) -> dict[str, list]:
    sent: dict[str, list] = {s.name: [] for s in STREAMS}
    pose = tcp_pose(HOME_JOINTS)
    for k in range(n):
        capture = t0 + k * 10_000_000
        stamp = Stamp(capture_ns=capture, receive_ns=capture + 3_000_000 + k, seq=k + 1)
        samples: dict[str, Sample] = {
            "arm": ArmState(
                stamp,
                HOME_JOINTS + 0.001 * k,
                np.full(6, 0.1 * k),
                pose[:3, 3] + 0.001 * k,
                pose[:3, :3],
                link_poses=link_poses(HOME_JOINTS + 0.001 * k),
            ),
        }
        if k % 3 == 0:
            samples["front"] = Frame(stamp, image(k, 48, 64))
            samples["gripper"] = GripperState(stamp, position=850.0 - k, target=800.0)
            samples["teleop"] = TeleopCommand(
                stamp,
                pose[:3, 3],
                pose[:3, :3],
                gripper=400.0 + k,
                sent_joints=HOME_JOINTS + 0.002 * k,
                source="test",
                meta={"phase": f"p{k}"},
            )
        if k % 4 == 0:
            samples["tactile"] = Frame(stamp, image(k + 100, 24, 32))
        for name, sample in samples.items():
            recorder.sink(name, sample)
            sent[name].append(sample)
        if k % 50 == 0:
            time.sleep(0.01)  # let the encoders keep up, as a real 100 Hz source would
    return sent


def read_all(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((schema.name if schema else "", message, decoded))
    return out


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def test_round_trip_every_message(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with Recorder(STREAMS) as recorder:
        info = EpisodeInfo(
            episode_id="abc", task="pick", instruction="pick it", operator="ada", rig={"name": "sim"}
        )
        recorder.start(path, info)
        assert recorder.recording and recorder.failure is None
        sent = feed(recorder, 300, now_ns())
        assert recorder.elapsed_s() > 0
        result = recorder.stop(Outcome(success=True, notes="clean grasp"))
        assert not recorder.recording and recorder.counts() == {}
    assert is_complete(path)
    got = read_all(path)
    topics = {"/front/image", "/tactile/image", "/arm/state", "/tf", "/gripper/state", "/teleop/command"}
    assert set(got) == topics
    schemas = {t: {s for s, _, _ in msgs} for t, msgs in got.items()}
    assert schemas == {
        "/front/image": {"foxglove.CompressedImage"},
        "/tactile/image": {"foxglove.CompressedImage"},
        "/arm/state": {"vtam.ArmState"},
        "/tf": {"foxglove.FrameTransforms"},
        "/gripper/state": {"vtam.GripperState"},
        "/teleop/command": {"vtam.TeleopCommand"},
    }
    for stream, topic in [
        ("front", "/front/image"),
        ("tactile", "/tactile/image"),
        ("arm", "/arm/state"),
        ("gripper", "/gripper/state"),
        ("teleop", "/teleop/command"),
    ]:
        assert len(got[topic]) == len(sent[stream]), topic
        assert result.counts[stream] == len(sent[stream])
        by_seq = {m.sequence: (m, d) for _, m, d in got[topic]}
        for sample in sent[stream]:
            message, decoded = by_seq[sample.stamp.seq]
            assert message.log_time == sample.stamp.receive_ns
            assert message.publish_time == sample.stamp.capture_ns
            assert decoded.timestamp.ToNanoseconds() == sample.stamp.capture_ns
            if isinstance(sample, Frame):
                assert decoded.format == "jpeg" and decoded.frame_id == stream
                back = decode_image(decoded.data)
                assert back.shape == sample.rgb.shape
                assert np.abs(back.astype(int) - sample.rgb.astype(int)).mean() < 3.0
            elif isinstance(sample, ArmState):
                np.testing.assert_array_equal(decoded.joints, sample.joints)
                np.testing.assert_array_equal(decoded.joint_velocities, sample.joint_velocities)
                np.testing.assert_array_equal(decoded.tcp_position, sample.tcp_position)
                np.testing.assert_allclose(decoded.tcp_orientation, matrix_to_quat_xyzw(sample.tcp_rotation))
                assert decoded.frame_counter == sample.stamp.seq
            elif isinstance(sample, GripperState):
                assert (decoded.position, decoded.target) == (sample.position, sample.target)
            elif isinstance(sample, TeleopCommand):
                assert decoded.gripper == sample.gripper and decoded.phase == sample.meta["phase"]
                assert decoded.source == "test" and decoded.tick == sample.stamp.seq
                assert sample.sent_joints is not None
                np.testing.assert_array_equal(decoded.sent_joints, sample.sent_joints)
    # one transform set per arm state: the links and the TCP
    assert len(got["/tf"]) == len(sent["arm"])
    tf = got["/tf"][0][2]
    assert [t.child_frame_id for t in tf.transforms][-1] == "tcp" and len(tf.transforms) == 8

    meta = metadata(path)
    assert meta["episode"]["task"] == "pick" and meta["episode"]["operator"] == "ada"
    assert json.loads(meta["episode"]["rig"]) == {"name": "sim"}
    assert meta["outcome"]["success"] == "success" and meta["outcome"]["notes"] == "clean grasp"
    sync = json.loads(meta["sync"]["report"])
    assert {s["name"] for s in sync["streams"]} == {s.name for s in STREAMS}
    arm_stats = next(s for s in sync["streams"] if s["name"] == "arm")
    assert arm_stats["count"] == 300 and arm_stats["dropped"] == 0
    assert arm_stats["achieved_hz"] == pytest.approx(100.0, rel=1e-3)

    sidecar = read_sidecar(path)
    assert sidecar is not None and sidecar["status"] == "complete"
    assert sidecar["outcome"]["success"] is True and sidecar["episode"]["task"] == "pick"
    assert result.stop_to_ready_s < 5.0


def test_refuses_to_start_without_free_disk(tmp_path: Path) -> None:
    free = shutil.disk_usage(tmp_path).free
    with Recorder(STREAMS, RecorderSettings(min_free_bytes=free * 4)) as recorder:
        with pytest.raises(RecorderError, match="free") as err:
            recorder.start(tmp_path / "ep.mcap", EpisodeInfo(episode_id="x", task="t"))
        assert str(tmp_path) in str(err.value)
    assert not (tmp_path / "ep.mcap").exists()


def test_never_overwrites_an_episode(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    path.write_bytes(b"precious")
    with Recorder(STREAMS) as recorder, pytest.raises(RecorderError, match="already exists"):
        recorder.start(path, EpisodeInfo(episode_id="x", task="t"))
    assert path.read_bytes() == b"precious"


def test_sink_never_blocks_and_counts_its_own_drops(tmp_path: Path) -> None:
    settings = RecorderSettings(queue_seconds=0.01, encoder_threads=1)
    with Recorder(STREAMS, settings) as recorder:
        recorder.start(tmp_path / "ep.mcap", EpisodeInfo(episode_id="x", task="t"))
        frame = Frame(Stamp(0, 0, 0), np.zeros((480, 640, 3), np.uint8))
        for k in range(2000):  # far faster than one encoder keeps up with: the queue fills and sheds
            recorder.sink("front", Frame(Stamp(k, k + 1, k + 1), frame.rgb))
        result = recorder.stop()
    front = next(s for s in result.sync.streams if s.name == "front")
    assert front.recorder_dropped > 0
    assert (
        front.recorder_dropped + result.counts["front"] == 2000
    )  # no call waited: what did not fit was shed


def test_depth_is_recorded_losslessly_when_the_camera_has_it(tmp_path: Path) -> None:
    streams = [StreamInfo("front", "image", 30.0, width=64, height=48, has_depth=True)]
    rng = np.random.default_rng(0)
    depths = [rng.integers(300, 4000, size=(48, 64), dtype=np.uint16) for _ in range(5)]
    with Recorder(streams) as recorder:
        recorder.start(tmp_path / "ep.mcap", EpisodeInfo(episode_id="d", task="t"))
        t0 = now_ns()
        for k, depth in enumerate(depths):
            recorder.sink("front", Frame(Stamp(t0 + k, t0 + k + 5, k + 1), image(k, 48, 64), depth=depth))
        result = recorder.stop()
    assert result.counts["front"] == 5
    got = read_all(tmp_path / "ep.mcap")
    assert len(got["/front/image"]) == 5 and len(got["/front/depth"]) == 5
    for (_, _, decoded), depth in zip(
        sorted(got["/front/depth"], key=lambda m: m[1].sequence), depths, strict=True
    ):
        assert decoded.format == "png"
        back = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert back is not None and back.dtype == np.uint16
        np.testing.assert_array_equal(back, depth)
