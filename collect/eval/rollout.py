"""Rollout: a trained policy drives the rig, chunk by chunk, through the arm's own safety limits.

`Pilot` takes the teleop input's place in the rig's 30 Hz control loop (`Rig.drive`). Every tick it keeps the
newest frame of each view the policy looks at, sends the current chunk's action for this tick, and hands an
observation to a worker thread when the next chunk is due (asynchronous inference, as lerobot's async client
does): the control loop never waits for the policy. Each action goes to `Arm.command_joints`, which clips to
the joint limits, the per-command step and the workspace exactly as for teleoperation.

A chunk's actions follow the arm's progress since its observation: when a chunk arrives it takes over at the
action for the current tick, as many actions in as the arm carried out since the observation was taken (those
are in the past and skipped). Ticks the arm held do not count, so a chunk asked for while the arm held still
(the first one, after a pause, while blocking) runs from its first action, and one asked just before the
current chunk ran out resumes where the arm stopped. A chunk with every action in the past is stale: it is
dropped and the current chunk goes on. With no action left, the arm holds its last target (sent again every
tick, marked `hold`, so the recorded actions stay at 30 Hz); those ticks are the trial's held share.

One chunk is computed at a time: the policy is one model on one machine, and a second request at once would
only slow the first (the policy server also answers one connection's requests in order). The next chunk is
asked for when the current one has no more actions left than the policy's recent latency (the median over the
last `LATENCY_WINDOW` chunks, in control ticks, as measured at this control loop) plus a margin, or `replan_s`
after the current chunk's observation, whichever comes first, and never before the current one has arrived. It
therefore arrives in time, and the arm never holds, while the latency (with its margin) stays below about half
the chunk; up to a whole chunk it streams with short holds. While the recent latency exceeds the whole chunk,
streaming would hold the arm longer than waiting does (a streamed chunk yields half its actions per latency,
H / 2L of the time moving, against H / (L + H) when the arm waits), so the pilot blocks: it asks only when the
chunk is done and holds the arm still while the policy looks. Streaming resumes as soon as the recent median
drops below the chunk again; one slow chunk barely moves the median.

The operator can `pause` (the arm holds, the chunk is dropped; `resume` asks for a fresh one), take over
(`Rig.drive(None)` hands the arm back to the teleop input) or stop the trial. A policy that fails raises out of
`next_command`, and the rig stops the arm.
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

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


LATENCY_WINDOW = 5  # chunks whose median latency sets the schedule: one slow chunk moves it little
LATENCY_MARGIN = 0.25  # ask this share of the latency (and one tick) earlier than the latency alone says


@dataclass
class PilotStats:
    """What a rollout measured: the policy's speed and the control loop's."""

    chunks: int = 0  # chunks received (stale ones included)
    latency_s: list[float] = field(default_factory=list)  # per chunk: observation taken -> chunk ready
    latency_ticks: list[int] = field(default_factory=list)  # per chunk: control ticks from its observation to
    # the tick that took it over (what the schedule plans with: it includes waiting for the next tick)
    policy_s: list[float] = field(default_factory=list)  # per chunk: what the policy itself reported
    ticks: int = 0  # control ticks that sent a chunk's action
    held_ticks: int = 0  # ticks the arm held its last target waiting for a chunk (paused ticks not counted)
    startup_ticks: int = 0  # of those, the ticks before the trial's first chunk (no policy can act sooner)
    tick_interval_s: list[float] = field(default_factory=list)  # between consecutive control ticks
    blocked_chunks: int = 0  # chunks computed with the arm held still (the policy was slower than its chunk)
    stale_chunks: int = 0  # chunks that arrived with every action in the past (dropped)

    @property
    def control_hz(self) -> float | None:
        """The achieved control rate (from the median tick interval)."""
        return 1.0 / float(np.median(self.tick_interval_s)) if self.tick_interval_s else None

    @property
    def held_share(self) -> float | None:
        """The share of the policy's ticks (pauses left out) on which the arm held, waiting for a chunk."""
        driven = self.ticks + self.held_ticks
        return self.held_ticks / driven if driven else None

    @property
    def blocking(self) -> bool:
        """Whether the policy was, for some chunks, too slow to stream."""
        return self.blocked_chunks > 0

    def summary(self) -> str:
        share = self.held_share
        held = f"{self.held_ticks} ticks held" + (f" ({share:.1%})" if share is not None else "")
        if self.chunks and self.startup_ticks:
            held += f", {self.startup_ticks} of them before the first chunk"
        if not self.chunks:
            return f"no chunk received; {self.ticks} actions sent, {held}"
        lat = np.asarray(self.latency_s) * 1e3
        notes = []
        if self.blocked_chunks:
            notes.append(f"{self.blocked_chunks} blocking: the policy was slower than its chunk")
        if self.stale_chunks:
            notes.append(f"{self.stale_chunks} stale")
        mode = f" ({'; '.join(notes)})" if notes else ""
        hz = self.control_hz
        control = f"control {hz:.1f} Hz; " if hz is not None else ""
        return (
            f"{self.chunks} chunks{mode}, latency median {np.median(lat):.0f} ms (max {lat.max():.0f} ms); "
            f"{control}{self.ticks} actions sent, {held}"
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
        self._generation = 0  # a chunk asked for before a reset or pause is dropped when it arrives
        self._reset_locked()

    def _reset_locked(self) -> None:
        self._history: dict[str, collections.deque[np.ndarray]] = {
            view: collections.deque(maxlen=self._history_len) for view in self.spec.views
        }
        self._tick = 0
        self._chunk: Chunk | None = None
        self._step = 0  # the index in the chunk of the action due at this tick
        self._horizon = self.spec.horizon  # actions per chunk (the last chunk's, once one came)
        self._pending: concurrent.futures.Future[tuple[Chunk, int, float]] | None = None
        self._asked_tick = 0  # the tick whose observation the pending request carries
        self._asked_blocking = False  # the pending request was made with the arm held still for it
        self._moved = 0  # actions sent since that observation: where the pending chunk takes over
        self._paused = False
        self._held: tuple[np.ndarray, float] | None = None  # the last target sent: joints, gripper opening
        self._last_tick_s: float | None = None
        self.stats = PilotStats()
        self.error: str | None = None

    # ---- what the operator does (any thread) ---------------------------------------------------------------
    def reset(self) -> None:
        """A new trial: forget frames, chunks and figures."""
        with self._lock:
            self._generation += 1
            self._reset_locked()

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
                blocking = self._too_slow_to_stream()
                if self._ask(arm, gripper, blocking=blocking) and blocking:
                    self._chunk = None  # the arm holds still while the policy looks at it
            chunk, step = self._chunk, self._step
            if chunk is None or step >= len(chunk.action):
                self.stats.held_ticks += 1
                self.stats.startup_ticks += not self.stats.chunks
                return self._holding(arm, gripper, now_ns, "waiting")  # until a chunk arrives
            self._step += 1
            self._moved += 1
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
    def _recent_latency_ticks(self) -> float | None:
        recent = self.stats.latency_ticks[-LATENCY_WINDOW:]
        return float(np.median(recent)) if recent else None

    def _too_slow_to_stream(self) -> bool:
        """The policy's recent latency exceeds its whole chunk: the arm would hold longer streaming than waiting."""
        latency = self._recent_latency_ticks()
        return latency is not None and latency > self._horizon

    def _due(self) -> bool:
        """Time to ask for the next chunk: none to run, this one done or `replan_s` old, or (streaming) it
        would run out before a chunk asked now arrives at the policy's recent latency, with margin."""
        chunk = self._chunk
        if chunk is None:
            return True
        remaining = len(chunk.action) - self._step
        if remaining <= 0 or self._step >= self.replan_ticks:
            return True
        if self._too_slow_to_stream():
            return False
        latency = self._recent_latency_ticks() or 0.0
        return remaining <= math.ceil(latency * (1 + LATENCY_MARGIN)) + 1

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
        chunk, generation, latency_s = pending.result()
        if generation != self._generation:
            return  # asked before a pause or reset: stale
        stats = self.stats
        stats.chunks += 1
        stats.latency_s.append(latency_s)
        stats.latency_ticks.append(self._tick - self._asked_tick)
        stats.policy_s.append(chunk.latency_s)
        stats.blocked_chunks += self._asked_blocking
        self._horizon = len(chunk.action)
        if self._moved >= len(chunk.action):
            stats.stale_chunks += 1  # the arm has carried out more actions since than the chunk holds
            return  # the current chunk (or the hold) goes on where it is
        self._chunk, self._step = chunk, self._moved

    def _ask(self, arm: ArmState, gripper: GripperState | None, *, blocking: bool) -> bool:
        """Hand the current observation to the policy's worker; False when a view has no frame yet."""
        images = {}
        for view, history in self._history.items():
            if not history:
                return False  # no frame of this view yet: ask at a later tick
            frames = list(history)
            # memory frames `stride` ticks apart, oldest first, then the current one; before the trial had
            # that many ticks, the oldest frame stands in (as training clamps windows to the episode start)
            picks = [
                frames[max(0, len(frames) - 1 - k * self.spec.memory_stride)]
                for k in range(self.spec.memory_frames, -1, -1)
            ]
            images[view] = np.stack(picks)
        observation = Observation(images=images, state=observation_state(arm, gripper), task=self.task)
        self._asked_tick, self._asked_blocking, self._moved = self._tick, blocking, 0
        self._pending = self._pool.submit(self._predict, observation, self._generation, time.perf_counter())
        return True

    def _predict(self, observation: Observation, generation: int, asked: float) -> tuple[Chunk, int, float]:
        chunk = self.policy.predict(observation)
        if chunk.action.ndim != 2 or chunk.action.shape[1] != 7:
            raise ValueError(
                f"the policy returned actions of shape {chunk.action.shape}; the rig needs (H, 7): "
                "6 joint targets and the gripper (a checkpoint trained with --action-space ee cannot drive it)"
            )
        if not np.isfinite(chunk.action).all():
            raise ValueError("the policy returned non-finite actions")
        return chunk, generation, time.perf_counter() - asked
