"""Plain-data snapshots of the simulated world, shared by the sim devices, the renderer and the tactile sim."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

GRIPPER_OPEN = 850.0  # xArm gripper units: 850 = open (85 mm between the finger pads), 0 = closed
GRIPPER_MM_PER_UNIT = 0.1

# how a pick-and-place episode ended (see WorldSnapshot.outcome)
Outcome = Literal["success", "crushed", "dropped"]


@dataclass(frozen=True, slots=True)
class TactileContact:
    """The gel's deformation under the object, in the sensor's image frame."""

    depth_mm: float  # press depth of the object into the gel, 0 .. ~1.5 mm
    shear_mm: tuple[float, float]  # tangential displacement of the gel surface (x right, y down in the image)
    center: tuple[float, float]  # contact centre in normalised image coordinates, (0.5, 0.5) = image centre
    radius: float  # contact patch radius as a fraction of the image width


@dataclass(frozen=True, slots=True)
class WorldSnapshot:
    """Everything the renderer and the sensors need at one instant (world frame = arm base, metres)."""

    t_ns: int  # host time of this physics step (collect.clock.now_ns)
    joints: np.ndarray  # (6,) rad, measured
    joint_velocities: np.ndarray  # (6,) rad/s
    link_poses: tuple[np.ndarray, ...]  # 4x4 poses: base, link1..link6 (7 entries)
    tcp_pose: np.ndarray  # 4x4 pose of the TCP (between the finger pads)
    gripper_position: float  # measured opening, 0 (closed) .. 850 (open)
    gripper_target: float
    chip_pose: np.ndarray  # 4x4 pose of the chip's centre
    chip_size: tuple[float, float, float]  # box dimensions (x, y, z) in metres (flatter once crushed)
    chip_grasped: bool
    plate_position: np.ndarray  # (3,) centre of the target plate on the table
    plate_radius: float
    contact: TactileContact | None  # None when the tactile finger touches nothing
    chip_crushed: bool = False  # squeezed too hard at some step of this episode: broken for good
    chip_dropped: bool = False  # slipped out of a too-light grip and fell off the plate this episode
    # ground truth no camera shows: the chip's thickness across the grip (the fragile variant varies it per
    # scene, collect.sim.tasks); renderers draw `chip_size`, the same for every chip
    chip_grip_width_m: float = 0.035

    @property
    def outcome(self) -> Outcome | None:
        """The episode's verdict so far: a crushed or dropped chip is a failure for good; an intact chip
        resting released on the plate is a success; anything else is undecided (None)."""
        if self.chip_crushed:
            return "crushed"
        if self.chip_dropped:
            return "dropped"
        on_plate = float(np.linalg.norm(self.chip_pose[:2, 3] - self.plate_position[:2])) < self.plate_radius
        return "success" if on_plate and not self.chip_grasped else None

    @classmethod
    def posed(
        cls,
        joints: np.ndarray,
        *,
        gripper: float,
        chip_pose: np.ndarray,
        t_ns: int = 0,
        chip_crushed: bool = False,
        chip_dropped: bool = False,
    ) -> WorldSnapshot:
        """A still world with the arm at `joints`, the chip at `chip_pose` on the table, nothing in contact
        (for rendering tests and benchmarks that pose the scene by hand); a crushed chip lies flattened."""
        from collect.kinematics import link_poses, tcp_pose
        from collect.sim.world import CHIP_SIZE, CRUSHED_CHIP_SIZE

        q = np.asarray(joints, dtype=float)
        return cls(
            t_ns=t_ns,
            joints=q,
            joint_velocities=np.zeros(6),
            link_poses=link_poses(q),
            tcp_pose=tcp_pose(q),
            gripper_position=float(gripper),
            gripper_target=float(gripper),
            chip_pose=chip_pose,
            chip_size=CRUSHED_CHIP_SIZE if chip_crushed else CHIP_SIZE,
            chip_grasped=False,
            plate_position=np.array([0.5, -0.25, 0.0]),
            plate_radius=0.09,
            contact=None,
            chip_crushed=chip_crushed,
            chip_dropped=chip_dropped,
        )
