"""A scripted operator for the simulated rig: pick the chip, place it on the plate, with randomised scenes.

It produces the same `TeleopCommand`s a person's input would (a smoothly moving Cartesian target and a gripper
target at the control rate), so `vtam record` makes meaningful demonstrations without anyone at the rig.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from collect.devices import ArmState, GripperState, Role, Stamp, StreamInfo, TeleopCommand
from collect.geometry import rot_z
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN

if TYPE_CHECKING:
    from collect.config import ScriptedTeleopConfig
    from collect.sim.state import WorldSnapshot
    from collect.sim.world import SimWorld

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing at the table, as at the xArm6's zero pose
GRASP_Z = 0.008  # TCP height when gripping the chip on the table (m)
CARRY_Z = 0.12
PLACE_Z = 0.016


class ScriptedTeleop:
    """approach -> descend -> grasp -> lift -> carry -> lower -> release -> retreat -> done."""

    def __init__(self, role: Role, config: ScriptedTeleopConfig, world: SimWorld) -> None:
        self.name = "scripted-operator"
        self.role = role
        self.config = config
        self.world = world
        self._rng = np.random.default_rng(0)
        self._phases: list[tuple[str, np.ndarray | None, float, float]] = []
        self._target: np.ndarray | None = None
        self._rotation = TOOL_DOWN
        self._gripper = GRIPPER_OPEN
        self._hold_until_s = 0.0
        self._t_s = 0.0
        self._tick = 0
        self.phase = "idle"

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "teleop", 30.0)]

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def on_episode_start(self, index: int, seed: int) -> None:
        """New scene (chip and plate at random places, arm home) and a fresh script for it."""
        self._rng = np.random.default_rng(seed)
        self.world.place_scene(self._rng)
        snap = self.world.snapshot()
        chip = snap.chip_pose
        yaw = float(np.arctan2(chip[1, 0], chip[0, 0]))
        self._rotation = rot_z(yaw) @ TOOL_DOWN  # fingers close across the chip's short side
        width = snap.chip_size[1] * 1e3 / GRIPPER_MM_PER_UNIT
        close_to = max(0.0, width - self.config.grasp_squeeze)
        cx, cy = chip[0, 3], chip[1, 3]
        px, py = snap.plate_position[:2]
        hover = 0.10 + self._rng.uniform(-0.02, 0.02)
        # (phase, waypoint or None to hold, gripper target, seconds to hold once reached)
        self._phases = [
            ("approach", np.array([cx, cy, hover]), GRIPPER_OPEN, 0.1),
            ("descend", np.array([cx, cy, GRASP_Z]), GRIPPER_OPEN, 0.2),
            ("grasp", None, close_to, 0.7),
            ("lift", np.array([cx, cy, CARRY_Z]), close_to, 0.1),
            ("carry", np.array([px, py, CARRY_Z]), close_to, 0.1),
            ("lower", np.array([px, py, PLACE_Z]), close_to, 0.2),
            ("release", None, GRIPPER_OPEN, 0.5),
            ("retreat", np.array([px, py, CARRY_Z + 0.03]), GRIPPER_OPEN, 0.0),
        ]
        self._target = snap.tcp_pose[:3, 3].copy()
        self._gripper = GRIPPER_OPEN
        self._hold_until_s = -1.0
        self._t_s = 0.0
        self._speed = self.config.speed_m_s * self._rng.uniform(0.85, 1.15)
        self.phase = self._phases[0][0]

    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        dt = 1.0 / 30.0
        self._t_s += dt
        self._tick += 1
        if self._target is None:
            self._target = arm.tcp_position.copy()
        if self._phases:
            name, waypoint, grip, hold_s = self._phases[0]
            self.phase = name
            self._gripper = grip
            reached = True
            if waypoint is not None:
                delta = waypoint - self._target
                dist = float(np.linalg.norm(delta))
                step = self._speed * dt
                self._target = waypoint.copy() if dist <= step else self._target + delta * (step / dist)
                # wait for the arm itself to arrive, as an operator watching it would
                reached = dist <= step and float(np.linalg.norm(arm.tcp_position - waypoint)) < 0.004
            # a gripper-only phase just holds: closing or opening fully takes well under its hold time
            if reached:
                if self._hold_until_s < 0:
                    self._hold_until_s = self._t_s + hold_s
                if self._t_s >= self._hold_until_s:
                    self._phases.pop(0)
                    self._hold_until_s = -1.0
        else:
            self.phase = "done"
        return TeleopCommand(
            stamp=Stamp(capture_ns=now_ns, receive_ns=now_ns, seq=self._tick),
            tcp_position=self._target.copy(),
            tcp_rotation=self._rotation.copy(),
            gripper=self._gripper,
            source="scripted",
            meta={"phase": self.phase},
        )

    def succeeded(self) -> bool:
        """Ground truth: the chip rests intact on the plate and the gripper has let go of it."""
        return self.world.task_outcome() == "success"

    can_judge = True  # the simulator knows the ground truth

    def task_outcome(self) -> str | None:
        """The sim's verdict so far: "success", "crushed", "dropped", or None while undecided."""
        return self.world.task_outcome()


def simulate(
    seconds: float, *, seed: int = 0, rate_hz: float = 30.0, config: ScriptedTeleopConfig | None = None
) -> Iterator[tuple[WorldSnapshot, TeleopCommand]]:
    """Run one scripted episode synchronously, without threads or clocks (for tests and benchmarks).

    Yields the world and the operator's command at each control tick; physics runs at its own 100 Hz inside.
    `config` changes the operator (say, a grasp squeeze that crushes or drops the chip).
    """
    from collect.config import ScriptedTeleopConfig, SimArmConfig, SimGripperConfig
    from collect.sim.devices import SimArm, SimGripper
    from collect.sim.world import SimWorld

    world = SimWorld(seed=seed)
    arm = SimArm("arm", SimArmConfig(), world)
    gripper = SimGripper("gripper", SimGripperConfig(), world)
    operator = ScriptedTeleop("teleop", config or ScriptedTeleopConfig(), world)
    operator.on_episode_start(0, seed)
    for k in range(round(seconds * rate_hz)):
        snap = world.step_for_test(1.0 / rate_hz)
        stamp = Stamp(snap.t_ns, snap.t_ns, k)
        state = ArmState(
            stamp, snap.joints, snap.joint_velocities, snap.tcp_pose[:3, 3], snap.tcp_pose[:3, :3]
        )
        command = operator.next_command(
            state, GripperState(stamp, snap.gripper_position, snap.gripper_target), snap.t_ns
        )
        assert command is not None
        sent = arm.command_pose(command.tcp_position, command.tcp_rotation)
        gripper.command(command.gripper)
        yield snap, replace(command, sent_joints=sent)
