"""A sim-only "oracle" policy: it picks the chip and places it on the plate from the simulator's ground truth.

It stands where a trained policy stands in an evaluation rollout (train.policy's `Policy`: an observation in, a
chunk of absolute joint targets out), so the rollout loop, the scoring and the fragile chip's failure modes can be
exercised without a checkpoint or a GPU: squeezing 40 units it succeeds, squeezing 250 it crushes the chip.

Like a trained policy it must not rely on how much of its previous chunk was executed (a caller runs the first
~30 of 54 actions, then asks again from the real state), so every call reads the phase afresh from the world
(is the chip held, on the plate?) and the observed joints, and plans the rest of the task from there.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from collect.geometry import rot_z, rotation_6d, transform
from collect.kinematics import JOINT_LIMITS, IKError, ik, tcp_pose
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN
from collect.sim.teleop import CARRY_Z, GRASP_Z, PLACE_Z, TOOL_DOWN
from train.policy import Chunk, PolicySpec

if TYPE_CHECKING:
    from collect.sim.world import SimWorld
    from train.policy import Observation

RETREAT_Z = CARRY_Z + 0.03  # where the TCP waits once the chip is placed, as the scripted operator does
NEAR_XY_M = 0.004  # the TCP counts as above a point when this close to it horizontally
ARRIVED_M = 0.001  # ... and at a point when this close to it
SETTLE_S = 0.2  # pause at the grasp (and the place) before the gripper moves: the arm lags its target a tick
RELEASE_S = 0.4  # hold open over the plate before retreating, so the fingers clear the chip

# a leg of the plan: (TCP waypoint, or None to hold where the previous leg ended, gripper target, hold seconds)
_Leg = tuple[np.ndarray | None, float, float]


class OraclePolicy:
    """Pick and place from ground truth, as a `train.policy.Policy` (`predict(observation) -> Chunk`).

    Chunks follow a straight TCP path at `speed_m_s` through hover, grasp, carry and place waypoints (tool
    pointing down, yawed to the chip like `collect.sim.teleop.ScriptedTeleop`), solved to joints by IK seeded
    from the observed joints; the gripper closes to the chip's width minus `squeeze_units`.
    """

    def __init__(
        self,
        world: SimWorld,
        *,
        squeeze_units: float = 40.0,
        horizon: int = 54,
        speed_m_s: float = 0.12,
        hover_m: float = 0.10,
        rate_hz: float = 30.0,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1 action, got {horizon}")
        if speed_m_s <= 0 or rate_hz <= 0:
            raise ValueError(f"speed_m_s ({speed_m_s}) and rate_hz ({rate_hz}) must be positive")
        if squeeze_units < 0:
            raise ValueError(f"squeeze_units ({squeeze_units}) is the closing past contact: use 0 or more")
        self.world = world
        self.squeeze_units = squeeze_units  # gripper units commanded past the chip's width (40 = 4 mm)
        self.horizon = horizon
        self.speed_m_s = speed_m_s
        self.hover_m = hover_m  # TCP height above the chip before descending onto it
        self.rate_hz = rate_hz  # the rate the caller executes actions at
        self.phase = "idle"  # the phase the latest chunk started in, for logs and tests (never read back)
        # it sees the world itself: no images, no memory; its identity names the squeeze, the one thing varied
        self._spec = PolicySpec(
            views=(),
            memory_frames=0,
            memory_stride=1,
            horizon=horizon,
            checkpoint=f"sim-oracle/squeeze_{squeeze_units:g}",
        )

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def predict(self, observation: Observation) -> Chunk:
        """A chunk of `horizon` actions from the observed state (16,): action (H, 7) absolute joint targets (rad)
        and gripper target / 850; state (H, 16) the predicted arm state; force (H, 3) zeros (no estimate)."""
        t0 = time.perf_counter()
        q = np.clip(np.asarray(observation.state[:6], dtype=float), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        gripper = float(observation.state[6]) * GRIPPER_OPEN
        tcp = tcp_pose(q)[:3, 3]
        legs, rotation, width = self._plan(tcp, gripper)
        positions, grips = self._sample(tcp, legs)
        actions = np.empty((self.horizon, 7))
        states = np.empty((self.horizon, 16))
        seed = q
        opening = gripper
        step_units = self.world.gripper_speed / self.rate_hz
        for k in range(self.horizon):
            try:
                seed = ik(transform(rotation, positions[k]), seed)
            except IKError as e:
                seed = e.joints  # the nearest reachable pose (within limits): go as far as the arm can
            seed = np.clip(seed, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
            # the fingers move at the gripper's speed and stop on the chip when closed onto it
            goal = max(grips[k], width) if grips[k] < width <= opening else grips[k]
            opening += float(np.clip(goal - opening, -step_units, step_units))
            pose = tcp_pose(seed)
            actions[k, :6] = seed
            actions[k, 6] = grips[k] / GRIPPER_OPEN
            states[k] = np.concatenate(
                [seed, [opening / GRIPPER_OPEN], pose[:3, 3], rotation_6d(pose[:3, :3])]
            )
        return Chunk(
            action=actions,
            force=np.zeros((self.horizon, 3)),
            state=states,
            latency_s=time.perf_counter() - t0,
        )

    def _plan(self, tcp: np.ndarray, gripper: float) -> tuple[list[_Leg], np.ndarray, float]:
        """The rest of the task from here: legs, the tool rotation, and the chip's width (gripper units)."""
        snap = self.world.snapshot()
        chip = snap.chip_pose
        # the chip is a box: a half turn looks the same, so keep the wrist within a quarter turn of straight
        yaw = float(np.arctan2(chip[1, 0], chip[0, 0]))
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
        rotation = rot_z(yaw) @ TOOL_DOWN
        width = snap.chip_grip_width_m * 1e3 / GRIPPER_MM_PER_UNIT  # the truth, not what the cameras show
        close_to = max(0.0, width - self.squeeze_units)
        plate = snap.plate_position[:2]
        cxy = chip[:2, 3]
        here = tcp[:2]

        def at(xy: np.ndarray, z: float) -> np.ndarray:
            return np.array([xy[0], xy[1], z])

        def settle(point: np.ndarray) -> float:
            # only a plan that still has to get there waits on arrival: once the observed TCP is there the
            # gripper moves at once, so a caller asking again every tick is never kept waiting
            return SETTLE_S if float(np.linalg.norm(tcp - point)) > ARRIVED_M else 0.0

        place = [
            (at(plate, PLACE_Z), close_to, settle(at(plate, PLACE_Z))),
            (None, GRIPPER_OPEN, RELEASE_S),
            (at(plate, RETREAT_Z), GRIPPER_OPEN, 0.0),
        ]
        if snap.chip_grasped:
            legs: list[_Leg] = []
            if float(np.linalg.norm(here - plate)) > NEAR_XY_M:
                if tcp[2] < CARRY_Z - 0.005:
                    legs.append((at(here, CARRY_Z), close_to, 0.0))  # lift straight up first
                legs.append((at(plate, CARRY_Z), close_to, 0.0))
                self.phase = "carry"
            else:
                self.phase = "place"
            return legs + place, rotation, width
        if snap.outcome == "success":
            self.phase = "retreat"
            return [(at(here, max(float(tcp[2]), RETREAT_Z)), GRIPPER_OPEN, 0.0)], rotation, width
        # the chip lies on the table: over it, down to it, close on it, then on to the plate
        lift = [(at(cxy, CARRY_Z), close_to, 0.0), (at(plate, CARRY_Z), close_to, 0.0)]
        closing_s = max(0.0, gripper - width) / self.world.gripper_speed + 0.15
        grasp_at = at(cxy, GRASP_Z)
        grasp: list[_Leg] = [(None, close_to, closing_s), *lift, *place]
        if gripper < width - 5.0:
            # closed without holding the chip (a missed grasp, or it slipped out): open before closing again
            reopen = (GRIPPER_OPEN - gripper) / self.world.gripper_speed + 0.1
            grasp = [(None, GRIPPER_OPEN, reopen), *grasp]
        elif snap.gripper_target >= width:
            grasp = [(None, GRIPPER_OPEN, settle(grasp_at)), *grasp]  # not closing yet: the arm settles first
        if float(np.linalg.norm(here - cxy)) > NEAR_XY_M:
            self.phase = "approach"
            legs = [(at(cxy, self.hover_m), GRIPPER_OPEN, 0.0), (grasp_at, GRIPPER_OPEN, 0.0)]
        elif tcp[2] > GRASP_Z + 0.002:
            self.phase = "descend"
            legs = [(grasp_at, GRIPPER_OPEN, 0.0)]
        else:
            self.phase = "grasp"
            closing = snap.gripper_target < width and gripper >= width - 5.0
            # the last millimetres, if any; once the fingers close the arm stays put until they hold the chip
            legs = [] if closing else [(grasp_at, GRIPPER_OPEN, 0.0)]
        return legs + grasp, rotation, width

    def _sample(self, start: np.ndarray, legs: list[_Leg]) -> tuple[np.ndarray, np.ndarray]:
        """TCP positions (H, 3) and gripper targets (H,) at each action's time along the legs, travelling at
        `speed_m_s` and holding where told; after the last leg the plan holds its end."""
        dt = 1.0 / self.rate_hz
        times = (np.arange(self.horizon) + 1) * dt
        positions = np.empty((self.horizon, 3))
        grips = np.empty(self.horizon)
        k = 0
        t = 0.0
        point = np.asarray(start, dtype=float)
        for waypoint, grip, hold_s in legs:
            target = point if waypoint is None else waypoint
            travel_s = float(np.linalg.norm(target - point)) / self.speed_m_s
            end = t + travel_s + hold_s
            while k < self.horizon and times[k] <= end:
                f = 1.0 if travel_s == 0 else min(1.0, (times[k] - t) / travel_s)
                positions[k] = point + f * (target - point)
                grips[k] = grip
                k += 1
            point, t = target, end
        if k < self.horizon:
            positions[k:] = point
            grips[k:] = legs[-1][1] if legs else GRIPPER_OPEN
        return positions, grips
