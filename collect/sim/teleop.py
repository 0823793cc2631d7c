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
from collect.sim.tasks import EASY, sim_task
from collect.sim.touch import TouchGrasp, TouchSense

if TYPE_CHECKING:
    from collect.config import ScriptedTeleopConfig
    from collect.sim.state import WorldSnapshot
    from collect.sim.world import SimWorld

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing at the table, as at the xArm6's zero pose
GRASP_Z = 0.008  # TCP height when gripping the chip on the table (m)
CARRY_Z = 0.12
PLACE_Z = 0.016


class ScriptedTeleop:
    """approach -> descend -> grasp -> lift -> carry -> lower -> release -> retreat -> done.

    Which grasp it makes depends on the episode's task (`collect.sim.tasks`) and its config: on the easy chip it
    closes `grasp_squeeze` past the chip's visible width; on the fragile chip it grasps by feel
    (`collect.sim.touch.TouchGrasp`: closes until the gel reports a press, checks the press after a short lift,
    tries again on air or a slip); with `closure` set it closes to that fixed gripper value on any chip and checks
    nothing (the vision-only bound of the fragile variant).
    """

    def __init__(self, role: Role, config: ScriptedTeleopConfig, world: SimWorld) -> None:
        self.name = "scripted-operator"
        self.role = role
        self.config = config
        self.world = world
        self._rng = np.random.default_rng(0)
        self._phases: list[tuple[str, np.ndarray | None, float, float]] = []
        self._touch: TouchGrasp | None = None
        self._sense: TouchSense | None = None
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

    def on_episode_start(self, index: int, seed: int, task: str = EASY.name) -> None:
        """New scene for `task` (chip and plate at random places, the chip's hidden physics, arm home) and a
        fresh script for it."""
        self._rng = np.random.default_rng(seed)
        self.world.place_scene(self._rng, task=sim_task(task))
        snap = self.world.snapshot()
        chip = snap.chip_pose
        yaw = float(np.arctan2(chip[1, 0], chip[0, 0]))
        self._rotation = rot_z(yaw) @ TOOL_DOWN  # fingers close across the chip's short side
        width = snap.chip_size[1] * 1e3 / GRIPPER_MM_PER_UNIT  # as the cameras show it
        if self.config.closure is not None:
            close_to = self.config.closure
        else:
            close_to = max(0.0, width - self.config.grasp_squeeze)
        cx, cy = chip[0, 3], chip[1, 3]
        hover = 0.10 + self._rng.uniform(-0.02, 0.02)
        self._touch = None
        if self.world.task.fragile and self.config.closure is None:
            if self._sense is None:
                self._sense = TouchSense()
            self._touch = TouchGrasp(self.world, self._sense, grasp_z=GRASP_Z, carry_z=CARRY_Z)
            self._phases = self._carry(close_to)  # once the touch grasp holds the chip
        else:
            # (phase, waypoint or None to hold, gripper target, seconds to hold once reached)
            self._phases = [
                ("approach", np.array([cx, cy, hover]), GRIPPER_OPEN, 0.1),
                ("descend", np.array([cx, cy, GRASP_Z]), GRIPPER_OPEN, 0.2),
                ("grasp", None, close_to, 0.7),
                *self._carry(close_to),
            ]
        self._target = snap.tcp_pose[:3, 3].copy()
        self._gripper = GRIPPER_OPEN
        self._hold_until_s = -1.0
        self._t_s = 0.0
        self._speed = self.config.speed_m_s * self._rng.uniform(0.85, 1.15)
        self.phase = "approach"

    def _carry(self, grip: float) -> list[tuple[str, np.ndarray | None, float, float]]:
        """The rest of the task once the chip is held at gripper target `grip`."""
        snap = self.world.snapshot()
        cx, cy = snap.chip_pose[0, 3], snap.chip_pose[1, 3]
        px, py = snap.plate_position[:2]
        return [
            ("lift", np.array([cx, cy, CARRY_Z]), grip, 0.1),
            ("carry", np.array([px, py, CARRY_Z]), grip, 0.1),
            ("lower", np.array([px, py, PLACE_Z]), grip, 0.2),
            ("release", None, GRIPPER_OPEN, 0.5),
            ("retreat", np.array([px, py, CARRY_Z + 0.03]), GRIPPER_OPEN, 0.0),
        ]

    def _move(self, waypoint: np.ndarray | None, arm: ArmState) -> bool:
        """Move the target toward `waypoint` at the operator's speed; True once the arm itself is there, as an
        operator watching it would wait (always True for None: hold)."""
        assert self._target is not None
        if waypoint is None:
            return True
        delta = waypoint - self._target
        dist = float(np.linalg.norm(delta))
        step = self._speed / 30.0
        self._target = waypoint.copy() if dist <= step else self._target + delta * (step / dist)
        return dist <= step and float(np.linalg.norm(arm.tcp_position - waypoint)) < 0.004

    def _feel(self, arm: ArmState, gripper: GripperState | None) -> bool:
        """One tick of the touch grasp while it is not done; False once it holds the chip (or gave up)."""
        touch = self._touch
        if touch is None:
            return False
        if touch.done and self.phase in ("lift", "carry") and not touch.holding():
            touch.done = False  # the chip slipped back out of the fingers: grasp it again, firmer
            touch.again(higher=False)
        if touch.done or touch.failed:
            return False
        chip_xy = self.world.snapshot().chip_pose[:2, 3]  # where the cameras show it now
        position = gripper.position if gripper is not None else GRIPPER_OPEN
        waypoint, self._gripper, self.phase = touch.step(chip_xy, arm.tcp_position, position)
        self._move(waypoint, arm)
        if touch.done:
            self._phases = self._carry(touch.gripper)
            self._hold_until_s = -1.0
        return True

    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        dt = 1.0 / 30.0
        self._t_s += dt
        self._tick += 1
        if self._target is None:
            self._target = arm.tcp_position.copy()
        if self._feel(arm, gripper):
            pass
        elif self._touch is not None and self._touch.failed:
            self.phase = "gave_up"  # out of attempts: hold, with the fingers open
            self._gripper = GRIPPER_OPEN
        elif self._phases:
            name, waypoint, grip, hold_s = self._phases[0]
            self.phase = name
            self._gripper = grip
            # a gripper-only phase just holds: closing or opening fully takes well under its hold time
            if self._move(waypoint, arm):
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

    def undecided_why(self) -> str:
        """For an episode that ended undecided: "never grasped" or "not placed" (collect.sim.world)."""
        return self.world.undecided_why()


def simulate(
    seconds: float,
    *,
    seed: int = 0,
    rate_hz: float = 30.0,
    config: ScriptedTeleopConfig | None = None,
    task: str = EASY.name,
) -> Iterator[tuple[WorldSnapshot, TeleopCommand]]:
    """Run one scripted episode of `task` synchronously, without threads or clocks (for tests and benchmarks).

    Yields the world and the operator's command at each control tick; physics runs at its own 100 Hz inside.
    `config` changes the operator (say, a grasp squeeze that crushes or drops the chip, or a fixed closure).
    """
    from collect.config import ScriptedTeleopConfig
    from collect.sim.world import SimWorld

    world = SimWorld(seed=seed)
    operator = ScriptedTeleop("teleop", config or ScriptedTeleopConfig(), world)
    operator.on_episode_start(0, seed, task)
    return drive(world, operator, seconds, rate_hz=rate_hz)


def drive(
    world: SimWorld, operator: ScriptedTeleop, seconds: float, *, rate_hz: float = 30.0
) -> Iterator[tuple[WorldSnapshot, TeleopCommand]]:
    """Step `world` synchronously with `operator` driving its arm and gripper through the sim devices' limits,
    yielding the world and the command at each control tick (`simulate` with an operator of your own)."""
    from collect.config import SimArmConfig, SimGripperConfig
    from collect.sim.devices import SimArm, SimGripper

    arm = SimArm("arm", SimArmConfig(), world)
    gripper = SimGripper("gripper", SimGripperConfig(), world)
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
