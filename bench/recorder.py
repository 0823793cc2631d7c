"""Recorder benchmarks on pre-rendered frames (the simulator's rendering cost excluded).

    .venv/bin/python -m bench.recorder            # all three figures
    .venv/bin/python -m bench.recorder --help

1. Ingest capacity: every stream of the default rig at full resolution (2 x 640x480 colour at 30 Hz, 320x240
   tactile at 25 Hz, arm 100 Hz, gripper and teleop 30 Hz) is replayed at k times its nominal rate by one
   feeder thread per stream on absolute deadlines; the highest k with no sample dropped by the recorder and
   the queues drained promptly is its sustained capacity, quoted as a multiple of 30 Hz.
2. CPU at 1x: process CPU while recording minus the same feeders with recording off, as a fraction of one core;
   MB per minute of episode.
3. Stop -> ready: time from `stop()` to being able to `start()` the next episode, median over episodes.
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import tyro

from collect.clock import Ticker, now_ns
from collect.config import RigConfig
from collect.devices import ArmState, Frame, GripperState, Sample, Stamp, StreamInfo, TeleopCommand
from collect.recorder.episode import EpisodeInfo
from collect.recorder.recorder import EpisodeResult, Recorder, RecorderSettings
from collect.sim.render import CameraModel, SceneRenderer, front_camera_pose, wrist_camera_pose
from collect.sim.tactile import GelSightRenderer
from collect.sim.teleop import simulate


@dataclass
class Args:
    seconds: float = 8.0  # length of each ingest trial
    multiples: tuple[float, ...] = (1, 2, 4, 6, 8, 12, 16)  # tick-rate multiples to try, in order
    cpu_seconds: float = 20.0  # length of the 1x CPU measurement
    episodes: int = 8  # episodes for the stop -> ready median
    frames: int = 90  # distinct pre-rendered frames per image stream


class Replay:
    """Pre-rendered samples of one scripted sim episode, replayed with fresh stamps."""

    def __init__(self, frames: int) -> None:
        self.streams = [s for device in RigConfig().build().values() for s in device.streams()]
        front = SceneRenderer(CameraModel.d455_color(640, 480), static_camera=True)
        wrist = SceneRenderer(CameraModel.d455_color(640, 480))
        gel = GelSightRenderer()
        rng = np.random.default_rng(0)
        self.images: dict[str, list[np.ndarray]] = {"front": [], "wrist": [], "tactile": []}
        self.arm: list[tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]] = []
        self.commands: list[TeleopCommand] = []
        for snap, command in simulate(frames / 30.0, seed=1):
            self.images["front"].append(front.render(snap, front_camera_pose()))
            self.images["wrist"].append(wrist.render(snap, wrist_camera_pose(snap.tcp_pose)))
            self.images["tactile"].append(gel.render(snap.contact, rng))
            self.arm.append((snap.joints, snap.tcp_pose, snap.link_poses))
            self.commands.append(command)

    def sample(self, stream: StreamInfo, k: int) -> Sample:
        t = now_ns()
        stamp = Stamp(capture_ns=t - 2_000_000, receive_ns=t, seq=k + 1)
        i = k % len(self.arm)
        if stream.kind in ("image", "tactile"):
            return Frame(stamp, self.images[stream.name][i])
        joints, pose, links = self.arm[i]
        if stream.kind == "arm":
            return ArmState(stamp, joints, np.zeros(6), pose[:3, 3], pose[:3, :3], link_poses=links)
        if stream.kind == "gripper":
            return GripperState(stamp, 850.0, 850.0)
        c = self.commands[i]
        return TeleopCommand(stamp, c.tcp_position, c.tcp_rotation, c.gripper, source="bench")


def feed(replay: Replay, recorder: Recorder | None, multiple: float, seconds: float) -> int:
    """Replay every stream at `multiple` x its rate for `seconds`; returns ticks the feeders missed."""
    stop = threading.Event()
    missed = [0]

    def run(stream: StreamInfo) -> None:
        ticker = Ticker(stream.rate_hz * multiple)
        k = 0
        while ticker.wait(stop):
            if recorder is not None:
                recorder.sink(stream.name, replay.sample(stream, k))
            else:
                replay.sample(stream, k)
            k += 1
        missed[0] += ticker.missed

    threads = [threading.Thread(target=run, args=(s,), daemon=True) for s in replay.streams]
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    return missed[0]


def record(
    replay: Replay, folder: Path, multiple: float, seconds: float, name: str
) -> tuple[EpisodeResult, int]:
    with Recorder(replay.streams, RecorderSettings(min_free_bytes=1 << 28)) as recorder:
        recorder.start(folder / f"{name}.mcap", EpisodeInfo(episode_id=name, task="bench"))
        missed = feed(replay, recorder, multiple, seconds)
        return recorder.stop(), missed


def main(args: Args) -> None:
    print("pre-rendering frames ...", flush=True)
    replay = Replay(args.frames)
    total_hz = sum(s.rate_hz for s in replay.streams)
    print(
        f"streams: {', '.join(f'{s.name} {s.rate_hz:g} Hz' for s in replay.streams)} ({total_hz:g} samples/s at 1x)"
    )
    with tempfile.TemporaryDirectory(prefix="vtam-bench-") as tmp:
        folder = Path(tmp)
        print(
            "\n1. ingest capacity (0 recorder drops, queues drained within 0.5 s, feeders on time for 99% of ticks)"
        )
        print(
            f"{'multiple':>8} {'tick Hz':>8} {'msgs/s':>10} {'rec drops':>10} "
            f"{'feeder missed':>14} {'drain s':>8}  ok"
        )
        best = 0.0
        for m in args.multiples:
            result, missed = record(replay, folder, m, args.seconds, f"ingest-{m:g}")
            drops = sum(s.recorder_dropped for s in result.sync.streams)
            expected = sum(st.rate_hz for st in replay.streams) * m * args.seconds
            # sustained means the recorder kept everything *and* the feeders really offered that rate
            ok = drops == 0 and result.stop_to_ready_s < 0.5 and missed <= 0.01 * expected
            print(
                f"{m:>8g} {30 * m:>8.0f} {result.messages / args.seconds:>10.0f} {drops:>10d} "
                f"{missed:>14d} {result.stop_to_ready_s:>8.3f}  {'yes' if ok else 'no'}",
                flush=True,
            )
            for f in folder.iterdir():
                f.unlink()
            if not ok:
                break
            best = m
        print(f"sustained ingest capacity: {best:g}x 30 Hz ({30 * best:.0f} Hz ticks, target >= 4x)")

        print(f"\n2. CPU at 1x over {args.cpu_seconds:g} s")
        proc = psutil.Process()
        c0 = proc.cpu_times()
        t0 = time.perf_counter()
        feed(replay, None, 1.0, args.cpu_seconds)
        idle = (sum(proc.cpu_times()[:2]) - sum(c0[:2])) / (time.perf_counter() - t0)
        c0 = proc.cpu_times()
        t0 = time.perf_counter()
        result, _ = record(replay, folder, 1.0, args.cpu_seconds, "cpu")
        busy = (sum(proc.cpu_times()[:2]) - sum(c0[:2])) / (time.perf_counter() - t0)
        mb_min = result.bytes / 2**20 / result.duration_s * 60
        print(f"feeders alone {idle:.3f} core, feeders + recorder {busy:.3f} core")
        print(f"recorder CPU at 30 Hz: {busy - idle:.3f} of one core (target <= 0.25)")
        print(
            f"episode size: {mb_min:.1f} MiB per minute ({result.bytes / 2**20:.1f} MiB in {result.duration_s:.1f} s)"
        )

        print(
            f"\n3. stop -> ready over {args.episodes} episodes of 3 s (stop() until the next start() returns)"
        )
        times = []
        with Recorder(replay.streams, RecorderSettings(min_free_bytes=1 << 28)) as recorder:
            recorder.start(folder / "stop-0.mcap", EpisodeInfo(episode_id="0", task="bench"))
            for i in range(1, args.episodes + 1):
                feed(replay, recorder, 1.0, 3.0)
                t0 = time.perf_counter()
                recorder.stop()
                recorder.start(folder / f"stop-{i}.mcap", EpisodeInfo(episode_id=str(i), task="bench"))
                times.append(time.perf_counter() - t0)
            recorder.stop()
        print(
            f"stop -> ready: median {statistics.median(times) * 1e3:.0f} ms, max {max(times) * 1e3:.0f} ms "
            "(target < 500 ms)"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
