"""Frame time of the simulated sensors' renderers: `.venv/bin/python -m bench.sim_render`.

Renders a few hundred frames of the arm sweeping over the table (gripper opening and closing) for the front and
the wrist camera, and as many GelSight frames of a contact moving and pressing harder, pinned to one CPU core
with cv2 single-threaded, and prints median / p95 milliseconds per frame. The rig's budgets on one core: 3 ms
per 640x480 camera frame, 2 ms per 320x240 GelSight frame.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from collect.sim.render import CameraModel, SceneRenderer, front_camera_pose, wrist_camera_pose
from collect.sim.state import WorldSnapshot
from collect.sim.tactile import GelSightRenderer, TactileContact

# a pose with the gripper 25 cm above the table, pointing down, and how far each joint swings about it
_READY = np.array([0.0, -0.45, -0.82, 0.0, 1.27, 0.0])
_SWING = np.array([0.7, 0.35, 0.35, 0.3, 0.3, 1.2])


def sweep(frames: int) -> list[WorldSnapshot]:
    """Snapshots of a smooth, non-repeating motion: each joint on its own sine, the gripper opening and closing."""
    snapshots = []
    rates = np.array([0.31, 0.53, 0.47, 0.71, 0.62, 0.89])
    chip = np.eye(4)
    chip[:3, 3] = (0.45, 0.05, 0.003)
    for k in range(frames):
        t = k / 30.0
        joints = _READY + _SWING * np.sin(2.0 * np.pi * rates * t)
        gripper = 425.0 + 425.0 * np.cos(2.0 * np.pi * 0.4 * t)
        snapshots.append(WorldSnapshot.posed(joints, gripper=gripper, chip_pose=chip, t_ns=int(t * 1e9)))
    return snapshots


def time_camera(renderer: SceneRenderer, snapshots: list[WorldSnapshot], wrist: bool) -> np.ndarray:
    """Milliseconds per frame for each snapshot (after two warm-up frames)."""
    front = front_camera_pose()
    for snap in snapshots[:2]:
        renderer.render(snap, wrist_camera_pose(snap.tcp_pose) if wrist else front)
    times = []
    for snap in snapshots:
        t0 = time.perf_counter_ns()
        renderer.render(snap, wrist_camera_pose(snap.tcp_pose) if wrist else front)
        times.append((time.perf_counter_ns() - t0) / 1e6)
    return np.array(times)


def time_tactile(frames: int) -> np.ndarray:
    """Milliseconds per GelSight frame while a contact slides and presses harder (every frame a new one)."""
    renderer, rng = GelSightRenderer(seed=3), np.random.default_rng(0)
    ms = []
    for step in range(frames):
        k = step % 50
        contact = TactileContact(0.5 + 0.01 * k, (0.002 * k, 0.0), (0.5, 0.5), 0.15)
        start = time.perf_counter()
        renderer.render(contact, rng)
        ms.append((time.perf_counter() - start) * 1e3)
    return np.array(ms)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    cv2.setNumThreads(1)
    camera = CameraModel.d455_color(args.width, args.height)
    snapshots = sweep(args.frames)
    print(f"{args.frames} frames at {args.width}x{args.height}, one core")
    for name, wrist in (("front", False), ("wrist", True)):
        ms = time_camera(SceneRenderer(camera, static_camera=not wrist), snapshots, wrist)
        print(
            f"{name:>6}: median {np.median(ms):.2f} ms  p95 {np.percentile(ms, 95):.2f} ms  max {ms.max():.2f} ms"
        )
    ms = time_tactile(args.frames)
    print(
        f"tactile: median {np.median(ms):.2f} ms  p95 {np.percentile(ms, 95):.2f} ms  max {ms.max():.2f} ms (320x240)"
    )


if __name__ == "__main__":
    main()
