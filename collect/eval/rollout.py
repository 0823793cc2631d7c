"""Rollout: a trained policy drives the rig, chunk by chunk, through the arm's own safety limits.

`Pilot` takes the teleop input's place in the rig's 30 Hz control loop (`Rig.drive`). Every tick it keeps the
newest frame of each view the policy looks at and, about once per `replan_s`, hands an observation to a worker
thread that asks the policy for a chunk (54 absolute joint targets + gripper, 1.8 s at 30 Hz). The control loop
never waits for the policy: it executes the chunk's action for the current tick, counting from the tick the
observation was taken (so a chunk that took 300 ms to compute starts 9 actions in), asks early enough that the
next chunk arrives before this one runs out, and when it runs out anyway the arm holds its last target (sent
again every tick, marked `hold`, so the recorded actions stay at 30 Hz). A
policy slower than its own chunk (the tiny preset on a busy CPU) cannot stream: the pilot then switches to
blocking, holding the arm still while the policy looks and running each chunk from its first action. Each
action goes to `Arm.command_joints`, which clips to the joint limits, the per-command step and the workspace
exactly as for teleoperation.

The operator can `pause` (the arm holds, the chunk is dropped; `resume` asks for a fresh one), take over
(`Rig.drive(None)` hands the arm back to the teleop input) or stop the trial. A policy that fails raises out of
`next_command`, and the rig stops the arm.
"""

from __future__ import annotations

import collections
import concurrent.futures
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from collect.devices import ArmState, Frame, GripperState, Role, Stamp, StreamInfo, TeleopCommand
from collect.geometry import rotation_6d
from collect.kinematics import tcp_pose
from collect.sim.state import GRIPPER_OPEN
from train.policy import Chunk, Observation, Policy, PolicySpec

FrameSource = Callable[[str], Frame | None]  # the newest frame of a stream (Rig.latest), or None


def observation_state(arm: ArmState, gripper: GripperState | None) -> np.ndarray:
    """observation.state (16,) as the converter writes it: joints, gripper opening / 850, TCP position, rot6d."""
    opening = (gripper.position if gripper is not None else GRIPPER_OPEN) / GRIPPER_OPEN
    return np.concatenate(
        [arm.joints, [opening], arm.tcp_position, rotation_6d(np.asarray(arm.tcp_rotation))]
    ).astype(np.float32)


@dataclass
class PilotStats:
    """What a rollout measured: the policy's speed and the control loop's."""

    chunks: int  # chunks received
    latency_s: list[float]  # per chunk: observation taken -> chunk ready (policy time, queueing included)
    policy_s: list[float]  # per chunk: what the policy itself reported
    ticks: int  # control ticks that sent an action
    held_ticks: int  # ticks that held the last target (waiting for the first chunk, or the chunk ran out)
    tick_interval_s: list[float]  # between consecutive control ticks
    blocking: bool = False  # the policy was too slow to stream: the arm held still during each inference

    @property
    def control_hz(self) -> float | None:
        """The achieved control rate (from the median tick interval)."""
        return 1.0 / float(np.median(self.tick_interval_s)) if self.tick_interval_s else None

    def summary(self) -> str:
        if not self.chunks:
            return f"no chunk received; {self.ticks} actions sent"
        lat = np.asarray(self.latency_s) * 1e3
        hz = self.control_hz
        mode = " (blocking: the policy is slower than its chunk)" if self.blocking else ""
        return (
            f"{self.chunks} chunks{mode}, latency median {np.median(lat):.0f} ms (max {lat.max():.0f} ms); "
            f"control {hz:.1f} Hz; {self.ticks} actions sent, {self.held_ticks} ticks held"
            if hz is not None
            else f"{self.chunks} chunks{mode}"
        )


class Pilot:
    """Drives the arm from a policy's chunks; plug it into a rig with `rig.drive(pilot)`."""

    def __init__(
        self,
        policy: Policy,
        spec: PolicySpec,
        frames: FrameSource,
        *,
        task: str,
        replan_s: float = 1.0,
        control_hz: float = 30.0,
        role: Role = "teleop",
    ) -> None:
        if replan_s <= 0:
            raise ValueError(f"replan_s must be positive, got {replan_s}")
        self.name = "policy"
        self.role = role
        self.policy = policy
        self.spec = spec
        self.frames = frames
        self.task = task
        self.control_hz = control_hz
        self.replan_ticks = max(1, round(replan_s * control_hz))
        self._history_len = spec.memory_frames * spec.memory_stride + 1
        self._lock = threading.Lock()
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="policy")
        self._reset_locked()

    def _reset_locked(self) -> None:
        self._history: dict[str, collections.deque[np.ndarray]] = {
            view: collections.deque(maxlen=self._history_len) for view in self.spec.views
        }
        self._tick = 0
        self._chunk: Chunk | None = None
        self._chunk_tick = 0  # the tick whose observation the chunk answers
        self._pending: concurrent.futures.Future[tuple[Chunk, int]] | None = None
        self._pending_tick = 0
        self._generation = 0  # a chunk asked for before a reset or pause is dropped when it arrives
        self._paused = False
        self._held: tuple[np.ndarray, float] | None = None  # the last target sent: joints, gripper opening
        self._last_tick_s: float | None = None
        self.stats = PilotStats(0, [], [], 0, 0, [])
        self.error: str | None = None

    # ---- what the operator does (any thread) ---------------------------------------------------------------
    def reset(self) -> None:
        """A new trial: forget frames, chunks and figures."""
        with self._lock:
            self._generation += 1
            generation = self._generation
            self._reset_locked()
            self._generation = generation

    def pause(self) -> None:
        """Hold the arm where it is and drop the chunk; `resume` asks the policy afresh."""
        with self._lock:
            self._paused = True
            self._chunk = None
            self._generation += 1

    def resume(self) -> None:
        with self._lock:
            self._paused = False

    @property
    def paused(self) -> bool:
        return self._paused

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    # ---- a TeleopInput, for the rig's control loop -------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "teleop", 30.0)]

    def open(self) -> None:
        pass

    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand:
        now_s = time.perf_counter()
        with self._lock:
            if self._last_tick_s is not None:
                self.stats.tick_interval_s.append(now_s - self._last_tick_s)
            self._last_tick_s = now_s
            self._tick += 1
            self._remember_frames()
            self._collect_chunk()
            if self._paused:
                return self._holding(arm, gripper, now_ns, "paused")
            if self._pending is None and self._due():
                self._ask(arm, gripper)
                if self.stats.blocking:
                    self._chunk = None  # the arm holds still while the policy looks at it
            chunk, step = self._chunk, self._tick - self._chunk_tick
            if chunk is None or step >= len(chunk.action):
                self.stats.held_ticks += 1
                return self._holding(arm, gripper, now_ns, "waiting")  # until a chunk arrives
            self.stats.ticks += 1
            action = chunk.action[step]
            self._held = (
                np.asarray(action[:6], dtype=float),
                float(np.clip(action[6], 0.0, 1.0)) * GRIPPER_OPEN,
            )
            return self._command(*self._held, now_ns, {"chunk": str(self.stats.chunks), "step": str(step)})

    def _holding(self, arm: ArmState, gripper: GripperState | None, now_ns: int, why: str) -> TeleopCommand:
        """The arm keeps the last target it was sent (before any, where it is): a command every tick all the
        same, so the recorded action stream stays at the control rate and says what the arm was told."""
        if self._held is None:
            self._held = (arm.joints.copy(), gripper.target if gripper is not None else GRIPPER_OPEN)
        return self._command(*self._held, now_ns, {"hold": why})

    def _command(
        self, joints: np.ndarray, opening: float, now_ns: int, meta: dict[str, str]
    ) -> TeleopCommand:
        pose = tcp_pose(joints)
        return TeleopCommand(
            stamp=Stamp(capture_ns=now_ns, receive_ns=now_ns, seq=self._tick),
            tcp_position=pose[:3, 3].copy(),
            tcp_rotation=pose[:3, :3].copy(),
            gripper=opening,
            joints=joints.copy(),
            source="policy",
            meta=meta,
        )

    # ---- inside the control tick (lock held) -------------------------------------------------------------------
    def _due(self) -> bool:
        """Time to ask for the next chunk: none yet, `replan_s` since the last observation, or (streaming) the
        chunk would run out before a new one can arrive at the policy's recent latency."""
        if self._chunk is None:
            return True
        step = self._tick - self._chunk_tick
        remaining = len(self._chunk.action) - step
        if step >= self.replan_ticks or remaining <= 0:
            return True
        if self.stats.blocking:
            return False
        recent = self.stats.latency_s[-5:]
        latency_ticks = float(np.median(recent)) * self.control_hz if recent else 0.0
        return remaining <= latency_ticks + 1

    def _remember_frames(self) -> None:
        for view, history in self._history.items():
            frame = self.frames(view)
            if frame is not None:
                history.append(frame.rgb)

    def _collect_chunk(self) -> None:
        pending = self._pending
        if pending is None or not pending.done():
            return
        self._pending = None
        error = pending.exception()
        if error is not None:
            self.error = f"the policy failed: {error}"
            raise RuntimeError(self.error) from error
        chunk, generation = pending.result()
        if generation != self._generation:
            return  # asked before a pause or reset: stale
        self.stats.chunks += 1
        if self.stats.blocking:
            # the arm held still since the observation: the chunk starts at its first action, now
            self._chunk, self._chunk_tick = chunk, self._tick
        elif self._tick - self._pending_tick >= len(chunk.action):
            # the policy took longer than its chunk lasts: it cannot stream, so from now on the arm holds
            # still during each inference (and the next observation is taken at once)
            self.stats.blocking = True
            self._chunk = None
        else:
            self._chunk, self._chunk_tick = chunk, self._pending_tick
        self.stats.policy_s.append(chunk.latency_s)

    def _ask(self, arm: ArmState, gripper: GripperState | None) -> None:
        images = {}
        for view, history in self._history.items():
            if not history:
                return  # no frame of this view yet: ask at a later tick
            frames = list(history)
            # memory frames `stride` ticks apart, oldest first, then the current one; before the trial had
            # that many ticks, the oldest frame stands in (as training clamps windows to the episode start)
            picks = [
                frames[max(0, len(frames) - 1 - k * self.spec.memory_stride)]
                for k in range(self.spec.memory_frames, -1, -1)
            ]
            images[view] = np.stack(picks)
        observation = Observation(images=images, state=observation_state(arm, gripper), task=self.task)
        generation, asked = self._generation, time.perf_counter()
        self._pending_tick = self._tick
        self._pending = self._pool.submit(self._predict, observation, generation, asked)

    def _predict(self, observation: Observation, generation: int, asked: float) -> tuple[Chunk, int]:
        chunk = self.policy.predict(observation)
        if chunk.action.ndim != 2 or chunk.action.shape[1] != 7:
            raise ValueError(
                f"the policy returned actions of shape {chunk.action.shape}; the rig needs (H, 7): "
                "6 joint targets and the gripper (a checkpoint trained with --action-space ee cannot drive it)"
            )
        if not np.isfinite(chunk.action).all():
            raise ValueError("the policy returned non-finite actions")
        self.stats.latency_s.append(time.perf_counter() - asked)
        return chunk, generation
