"""Target-pose teleoperation: the operator places a target (the app's gizmo and keys) and the arm follows it.

The command moves toward the target at a bounded speed, so a target dragged far away, or a jump in the input,
never becomes one large step; the arm driver clamps again to its workspace and per-step limit. On the
simulated rig the scripted operator can take over ("autopilot"), which is how demos are recorded hands-free
and how the sim knows whether the task succeeded.

The bounded-step helpers (`step_toward`, `rotate_toward`, `axis_angle_matrix`) are shared with the other
teleop inputs that integrate a target, e.g. the SpaceMouse (collect/drivers/spacemouse.py).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from collect.devices import ArmState, GripperState, Role, Stamp, StreamInfo, TeleopCommand
from collect.kinematics import DEFAULT_WORKSPACE

if TYPE_CHECKING:
    from collect.config import TargetTeleopConfig
    from collect.sim.teleop import ScriptedTeleop

GRIPPER_RANGE = (0.0, 850.0)  # xArm gripper units: 0 closed, 850 open


def step_toward(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move `current` (3,) toward `target` by at most `max_step` (a straight line; `target` when nearer)."""
    step = target - current
    dist = float(np.linalg.norm(step))
    return target.copy() if dist <= max_step else current + step * (max_step / dist)


def axis_angle_matrix(rotation_vector: np.ndarray) -> np.ndarray:
    """Rotation (3x3) by |v| rad about the axis v / |v| (Rodrigues); the identity for a zero vector."""
    v = np.asarray(rotation_vector, dtype=float).reshape(3)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * (kx @ kx)


def rotate_toward(current: np.ndarray, target: np.ndarray, max_angle: float) -> np.ndarray:
    """Rotate `current` toward `target` by at most `max_angle` rad (about the axis of their difference)."""
    delta = target @ current.T
    angle = float(np.arccos(np.clip((np.trace(delta) - 1.0) / 2.0, -1.0, 1.0)))
    if angle <= max_angle or angle < 1e-9:
        return target.copy()
    axis = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0], delta[1, 0] - delta[0, 1]])
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:  # a half turn: no unique axis, keep the current orientation rather than guess
        return current.copy()
    return axis_angle_matrix(axis * (max_angle / norm)) @ current


class TargetTeleop:
    """Follows a target pose set from another thread (`set_target`, `nudge`, `set_gripper`).

    Until a target is set, and after every episode start, it holds the measured pose.
    """

    def __init__(
        self, role: Role, config: TargetTeleopConfig, scripted: ScriptedTeleop | None = None
    ) -> None:
        self.name = "target-teleop"
        self.role = role
        self.config = config
        self._scripted = scripted
        self._lock = threading.Lock()
        self._target_p: np.ndarray | None = None
        self._target_r: np.ndarray | None = None
        self._command_p: np.ndarray | None = None
        self._command_r: np.ndarray | None = None
        self._gripper = GRIPPER_RANGE[1]
        self._autopilot = False
        self._tick = 0

    # ---- Device --------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "teleop", 30.0)]

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    # ---- inputs (any thread) -------------------------------------------------------------------------------
    @property
    def can_autopilot(self) -> bool:
        return self._scripted is not None

    @property
    def autopilot(self) -> bool:
        return self._autopilot

    def set_autopilot(self, on: bool) -> None:
        if on and self._scripted is None:
            raise ValueError("autopilot needs the simulated rig's scripted operator")
        with self._lock:
            if on and not self._autopilot and self._scripted is not None and self._command_p is not None:
                self._scripted._target = self._command_p.copy()  # the script starts from where the arm is
            self._autopilot = on

    def set_target(self, position: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """A new target pose in the base frame (clamped to the workspace); None keeps the orientation."""
        p = DEFAULT_WORKSPACE.clamp(np.asarray(position, dtype=float).reshape(3))
        with self._lock:
            self._target_p = p
            if rotation is not None:
                self._target_r = np.asarray(rotation, dtype=float).reshape(3, 3)

    def nudge(self, delta: np.ndarray) -> None:
        """Move the target by `delta` (3,) m (the keyboard's steps)."""
        with self._lock:
            base = self._target_p if self._target_p is not None else self._command_p
        if base is not None:
            self.set_target(base + np.asarray(delta, dtype=float))

    def set_gripper(self, value: float) -> None:
        with self._lock:
            self._gripper = float(np.clip(value, *GRIPPER_RANGE))

    def hold(self) -> None:
        """Drop the target: the arm holds where it is measured at the next tick (the input was released, a stop
        cleared, or a policy drove the arm since this input last commanded it)."""
        with self._lock:
            self._target_p = self._target_r = self._command_p = self._command_r = None

    def target(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(position, rotation, gripper) the arm is heading to, or None before the first control tick."""
        with self._lock:
            p = self._target_p if self._target_p is not None else self._command_p
            r = self._target_r if self._target_r is not None else self._command_r
            return None if p is None or r is None else (p.copy(), r.copy(), self._gripper)

    # ---- episodes and ground truth (the sim only) -----------------------------------------------------------
    def on_episode_start(self, index: int, seed: int, task: str) -> None:
        if self._scripted is not None:  # the sim places a new scene of the task, the arm goes home
            self._scripted.on_episode_start(index, seed, task)
        with self._lock:
            self._target_p = self._target_r = self._command_p = self._command_r = None
            self._gripper = GRIPPER_RANGE[1]

    def ground_truth(self) -> bool | None:
        """Whether the sim's task succeeded (None on a real rig: the operator says)."""
        return None if self._scripted is None else self._scripted.succeeded()

    @property
    def can_judge(self) -> bool:
        """Whether `task_outcome` knows the truth (on the sim rig)."""
        return self._scripted is not None

    def task_outcome(self) -> str | None:
        """The sim's verdict so far ("success", "crushed", "dropped" or None; always None on a real rig)."""
        return None if self._scripted is None else self._scripted.world.task_outcome()

    def undecided_why(self) -> str | None:
        """On the sim, why an undecided episode failed ("never grasped", "not placed"); None on a real rig."""
        return None if self._scripted is None else self._scripted.undecided_why()

    @property
    def phase(self) -> str:
        return self._scripted.phase if (self._scripted is not None and self._autopilot) else ""

    # ---- the control loop ----------------------------------------------------------------------------------
    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        self._tick += 1
        if self._autopilot and self._scripted is not None:
            command = self._scripted.next_command(arm, gripper, now_ns)
            if command is not None:
                with self._lock:  # taking over from the autopilot continues from where it is
                    self._command_p, self._command_r = (
                        command.tcp_position.copy(),
                        command.tcp_rotation.copy(),
                    )
                    self._target_p, self._target_r = self._command_p.copy(), self._command_r.copy()
                    self._gripper = command.gripper
            return command
        dt = 1.0 / 30.0
        with self._lock:
            if self._command_p is None or self._command_r is None:
                self._command_p, self._command_r = arm.tcp_position.copy(), arm.tcp_rotation.copy()
            target_p = self._target_p if self._target_p is not None else self._command_p
            target_r = self._target_r if self._target_r is not None else self._command_r
            self._command_p = step_toward(self._command_p, target_p, self.config.max_speed_m_s * dt)
            self._command_r = rotate_toward(self._command_r, target_r, self.config.max_rot_speed_rad_s * dt)
            gripper_target = self._gripper
            p, r = self._command_p.copy(), self._command_r.copy()
        return TeleopCommand(
            stamp=Stamp(capture_ns=now_ns, receive_ns=now_ns, seq=self._tick),
            tcp_position=p,
            tcp_rotation=r,
            gripper=gripper_target,
            source="web",
        )
