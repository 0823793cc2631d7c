"""The simulated tabletop: an xArm6 with its gripper, a fragile chip to pick and a plate to place it on.

The chip is fragile and smooth: squeezed more than its crush margin past first contact it is crushed, and a grip
too light for the load it carries (its weight plus its inertia) lets it slip out and fall. How thick it is across
the grip, its margin and its friction are the scene's hidden `ChipPhysics`, drawn for the episode's task
(`collect.sim.tasks`: the easy chip is always the same, the fragile one varies). `task_outcome()`
judges an episode from that ground truth, for the scripted operator and for policy evaluation.

One physics thread steps the world at 100 Hz against absolute deadlines; the simulated devices only read
immutable `WorldSnapshot`s (swapped atomically), so cameras, tactile sensor and arm stream never contend for
more than a pointer. Devices `acquire()` the world when they open and `release()` it when they close; the
thread runs while at least one holds it.
"""

from __future__ import annotations

import threading

import numpy as np

from collect.clock import Ticker, now_ns
from collect.geometry import rot_z, transform
from collect.kinematics import (
    HOME_JOINTS,
    JOINT_LIMITS,
    ik,
    link_poses,
    tcp_pose,
)
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN, Outcome, TactileContact, WorldSnapshot
from collect.sim.tasks import EASY, ChipPhysics, SimTask

PHYSICS_HZ = 100.0
CHIP_SIZE = (0.050, 0.035, 0.006)  # m: the chip is gripped across its 35 mm side
CRUSHED_CHIP_SIZE = (0.052, 0.035, 0.0025)  # m: a crushed chip lies flattened (and the renderers darken it)
PLATE_RADIUS = 0.06
PLATE_TOP = 0.004  # m: where a chip put on the plate rests its bottom face
# the span of the finger pad that maps onto the gel image (the gel itself is ~19 x 14 mm; objects held off the
# pad's centre press it off-centre, but stay on the image)
GEL_WIDTH_M = 0.032
GEL_HEIGHT_M = 0.024
PRESS_MM_PER_SQUEEZE_MM = 0.25  # gel press depth per mm of gripper closing commanded past first contact
MAX_PRESS_MM = 1.5
SHEAR_MM_PER_G = 0.15  # tangential gel displacement per 1 g of load on the chip
# The easy chip (collect.sim.tasks.ChipPhysics' defaults) breaks when the fingers are commanded 10 mm past
# first contact. The scripted operator squeezes 4 mm (grasp_squeeze 40 units) and a slider grasp a few mm, far
# below; the app's `G` key closes fully, 35 mm past contact on the 35 mm chip, far above: only a careless grasp
# crushes it, and any full close does. Its friction grip holds a load (in g, the chip's weight = 1 g at rest)
# growing with the squeeze, 0.8 mm per g: 4 mm holds 5 g, several times the ~1-2 g a carry at 0.12 m/s puts on
# it; below 0.8 mm (barely touching) it cannot even carry the chip's weight, so it slips out once lifted. The
# fragile variant draws these per scene (collect.sim.tasks).
CRUSH_SQUEEZE_MM = ChipPhysics().crush_squeeze_mm
SLIP_MM_PER_G = ChipPhysics().slip_mm_per_g
# A chip less than this above where it would rest is still carried by the table (or the plate), so a light
# touch on a resting chip, or the first millimetres of a lift, never count as a slip.
LIFT_CLEARANCE_M = 0.002


class SimWorld:
    """Shared state of the simulated rig, stepped at 100 Hz by its own thread while acquired."""

    def __init__(self, *, seed: int = 0, max_joint_speed: float = 1.5, gripper_speed: float = 1500.0) -> None:
        self._rng = np.random.default_rng(seed)
        self.max_joint_speed = max_joint_speed
        self.gripper_speed = gripper_speed
        self._lock = threading.Lock()
        self._stepped = threading.Condition(self._lock)
        self._users = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._joints = HOME_JOINTS.copy()
        self._joint_target = HOME_JOINTS.copy()
        self._velocities = np.zeros(6)
        self._gripper = GRIPPER_OPEN  # where the fingers are (they stop on the chip)
        self._motor = GRIPPER_OPEN  # where the gripper's motor is, and says it is (see ChipPhysics.yields)
        self._gripper_target = GRIPPER_OPEN
        self._chip = np.eye(4)
        self._grasp_offset: np.ndarray | None = None  # chip pose in the TCP frame while held
        self._plate = np.zeros(3)
        self._tcp_velocity = np.zeros(3)
        self._tcp_accel = np.zeros(3)
        self._crushed = False
        self._ever_grasped = False  # the fingers held the chip at some step of this episode
        self._dropped = False  # the chip slipped out of the fingers and fell off the plate
        self._regrip_blocked = False  # a slipped chip slides along the pads: no hold until the fingers open
        self._halted = False
        self._task = EASY
        self._physics = ChipPhysics()  # the scene's hidden chip (collect.sim.tasks)
        self._snapshot: WorldSnapshot
        self.place_scene()

    # ---- lifecycle -------------------------------------------------------------------------------------
    def acquire(self) -> None:
        with self._lock:
            self._users += 1
            if self._thread is None:
                self._stop.clear()
                self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
                self._thread.start()

    def release(self) -> None:
        with self._lock:
            self._users = max(0, self._users - 1)
            thread = self._thread if self._users == 0 else None
            if thread is not None:
                self._stop.set()
                self._thread = None
        if thread is not None:
            thread.join(timeout=2.0)

    # ---- what devices read -----------------------------------------------------------------------------
    def snapshot(self) -> WorldSnapshot:
        return self._snapshot

    def task_outcome(self) -> Outcome | None:
        """The episode's verdict from ground truth (see `WorldSnapshot.outcome`): "crushed" or "dropped" from
        the step it happens until the next `place_scene` (terminal failures), "success" while the chip rests
        released and intact on the plate, None while undecided."""
        return self._snapshot.outcome

    def undecided_why(self) -> str:
        """Why an episode without a verdict failed, from ground truth: the chip was "never grasped", or it was
        held at some point but "not placed" (it slipped back onto the table, or time ran out on the way)."""
        return "not placed" if self._ever_grasped else "never grasped"

    def wait_for_step(self, after_ns: int, timeout_s: float) -> WorldSnapshot | None:
        """Block until a physics step newer than `after_ns` is published; None on timeout."""
        with self._stepped:
            ok = self._stepped.wait_for(lambda: self._snapshot.t_ns > after_ns, timeout=timeout_s)
            return self._snapshot if ok else None

    # ---- what devices command --------------------------------------------------------------------------
    def set_joint_target(self, joints: np.ndarray) -> None:
        with self._lock:
            if not self._halted:
                self._joint_target = np.clip(joints, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])

    def solve_pose(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Joints reaching the TCP pose, seeded from the current target; raises IKError when unreachable."""
        with self._lock:
            seed = self._joint_target.copy()
        return ik(transform(rotation, position), seed)

    def set_gripper_target(self, position: float) -> None:
        with self._lock:
            if not self._halted:
                self._gripper_target = float(np.clip(position, 0.0, GRIPPER_OPEN))

    def halt(self) -> None:
        """Emergency stop: hold the measured joints and ignore commands until `resume()`."""
        with self._lock:
            self._halted = True
            self._joint_target = self._joints.copy()

    def resume(self) -> None:
        with self._lock:
            self._halted = False

    @property
    def halted(self) -> bool:
        return self._halted

    @property
    def task(self) -> SimTask:
        """The task of the scene in place (its chips' hidden physics)."""
        return self._task

    def place_scene(self, rng: np.random.Generator | None = None, *, task: SimTask | None = None) -> None:
        """Start a new episode: arm home, gripper open, chip and plate at random places on the table, and the
        chip's hidden physics drawn for `task` (default: the task of the scene before)."""
        rng = self._rng if rng is None else rng
        task = self._task if task is None else task
        while True:
            chip_xy = np.array([rng.uniform(0.30, 0.48), rng.uniform(-0.20, 0.20)])
            plate_xy = np.array([rng.uniform(0.30, 0.50), rng.uniform(-0.25, 0.25)])
            if np.linalg.norm(chip_xy - plate_xy) > 0.18:
                break
        yaw = rng.uniform(-0.6, 0.6)
        physics = task.chip(rng)
        with self._lock:
            self._task, self._physics = task, physics
            self._joints = HOME_JOINTS.copy()
            self._joint_target = HOME_JOINTS.copy()
            self._velocities = np.zeros(6)
            self._gripper = self._gripper_target = self._motor = GRIPPER_OPEN
            self._grasp_offset = None
            self._crushed = self._dropped = self._regrip_blocked = self._ever_grasped = False
            self._chip = transform(rot_z(yaw), [chip_xy[0], chip_xy[1], CHIP_SIZE[2] / 2])
            self._plate = np.array([plate_xy[0], plate_xy[1], 0.0])
            self._halted = False
            self._tcp_velocity[:] = 0.0
            self._tcp_accel[:] = 0.0
            self._snapshot = self._make_snapshot(now_ns(), None)  # readers see the new scene at once

    # ---- physics ---------------------------------------------------------------------------------------
    def _run(self) -> None:
        ticker = Ticker(PHYSICS_HZ)
        dt = 1.0 / PHYSICS_HZ
        while ticker.wait(self._stop):
            with self._stepped:
                contact = self._step(dt)
                self._snapshot = self._make_snapshot(now_ns(), contact)
                self._stepped.notify_all()

    def _step(self, dt: float) -> TactileContact | None:
        old_tcp = tcp_pose(self._joints)[:3, 3]
        delta = self._joint_target - self._joints
        # scale all joints together so the arm moves along a straight line in joint space
        scale = max(1.0, float(np.max(np.abs(delta))) / (self.max_joint_speed * dt))
        step = delta / scale
        self._joints = self._joints + step
        self._velocities = step / dt
        tcp = tcp_pose(self._joints)
        velocity = (tcp[:3, 3] - old_tcp) / dt
        self._tcp_accel = 0.8 * self._tcp_accel + 0.2 * (velocity - self._tcp_velocity) / dt
        self._tcp_velocity = velocity

        extent = self._chip_width_between_fingers(tcp)
        width_units = None if extent is None else extent * 1e3 / GRIPPER_MM_PER_UNIT
        held = self._grasp_offset is not None
        if self._regrip_blocked and (width_units is None or self._gripper_target > self._gripper):
            self._regrip_blocked = False  # the fingers open, or the chip is out of their reach
        direction = np.sign(self._gripper_target - self._gripper)
        self._gripper += direction * min(abs(self._gripper_target - self._gripper), self.gripper_speed * dt)
        travel = self._gripper_target - self._motor
        self._motor += float(np.sign(travel)) * min(abs(travel), self.gripper_speed * dt)
        if width_units is not None and self._gripper <= width_units and not self._regrip_blocked:
            # the fingers stop on the chip: the commanded squeeze past contact presses the gel
            self._gripper = width_units
            if not held:
                self._grasp_offset = np.linalg.inv(tcp) @ self._chip
                self._ever_grasped = True
                held = True
        if held and self._gripper_target > _or(width_units, self._gripper) + 10.0:
            self._release(tcp)
            held = False
        if not held:
            return None
        assert self._grasp_offset is not None
        self._chip = tcp @ self._grasp_offset
        width = _or(width_units, self._gripper)
        squeeze_mm = max(0.0, (width - self._gripper_target) * GRIPPER_MM_PER_UNIT)
        if squeeze_mm > self._physics.crush_squeeze_mm:
            self._crushed = True  # for good: it stays crushed (and in the fingers) until the next scene
        # load on the chip, in g: gravity plus its inertia, expressed in the tool frame (x, z span the pad)
        load_tool = tcp[:3, :3].T @ ((np.array([0.0, 0.0, -9.81]) - self._tcp_accel) / 9.81)
        if self._lifted() and float(np.linalg.norm(load_tool)) > squeeze_mm / self._physics.slip_mm_per_g:
            # the grip cannot carry the load: the chip slides out and falls, as if let go; from low enough
            # (the fragile variant) it lands intact and can be picked again
            fell_m = float(self._chip[2, 3]) - self._rest_z()
            self._release(tcp)
            self._regrip_blocked = True
            if not self._on_plate() and fell_m > self._physics.fall_safe_m:
                self._dropped = True
            return None
        return self._contact(squeeze_mm, load_tool)

    def _chip_width_between_fingers(self, tcp: np.ndarray) -> float | None:
        """The chip's extent along the fingers' closing axis if it sits between the pads, else None."""
        local = self._grasp_offset if self._grasp_offset is not None else np.linalg.inv(tcp) @ self._chip
        x, y, z = local[:3, 3]
        half = np.array([CHIP_SIZE[0], self._physics.grip_width_m, CHIP_SIZE[2]]) / 2
        closing_axis = local[:3, :3].T @ np.array([0.0, 1.0, 0.0])  # tool y in the chip frame
        extent = float(2 * np.sum(np.abs(closing_axis) * half))
        pad_half_height = 0.012  # the finger pads span ~24 mm along the tool z axis
        opening = self._gripper * GRIPPER_MM_PER_UNIT * 1e-3
        chip = self._physics
        # the pads must span the part that can be pinched (tool z points down: a rim curled up lies higher)
        pinched = abs(z - chip.rim_rise_m - chip.pinch_z_m) < min(chip.pinch_tol_m, pad_half_height)
        between = abs(x) < 0.02 and pinched and abs(y) + extent / 2 <= opening / 2 + 0.002
        return extent if between or self._grasp_offset is not None else None

    def _release(self, tcp: np.ndarray) -> None:
        self._grasp_offset = None
        # drop onto the plate or the table, keeping the chip's heading
        xy = self._chip[:2, 3]
        yaw = float(np.arctan2(self._chip[1, 0], self._chip[0, 0]))
        self._chip = transform(rot_z(yaw), [xy[0], xy[1], self._rest_z()])

    def _chip_size(self) -> tuple[float, float, float]:
        return CRUSHED_CHIP_SIZE if self._crushed else CHIP_SIZE

    def _on_plate(self) -> bool:
        return float(np.linalg.norm(self._chip[:2, 3] - self._plate[:2])) < PLATE_RADIUS

    def _rest_z(self) -> float:
        """Height of the chip's centre were it lying where it is now: on the plate or on the table."""
        return self._chip_size()[2] / 2 + (PLATE_TOP if self._on_plate() else 0.0)

    def _lifted(self) -> bool:
        return float(self._chip[2, 3]) > self._rest_z() + LIFT_CLEARANCE_M

    def _contact(self, squeeze_mm: float, load_tool: np.ndarray) -> TactileContact:
        depth = min(MAX_PRESS_MM, 0.08 + PRESS_MM_PER_SQUEEZE_MM * squeeze_mm)
        shear = (SHEAR_MM_PER_G * float(load_tool[0]), SHEAR_MM_PER_G * float(load_tool[2]))
        assert self._grasp_offset is not None
        cx, _, cz = self._grasp_offset[:3, 3]
        cz -= self._physics.rim_rise_m  # the pads press where they pinch: a curled rim's edge
        center = (0.5 + float(cx) / GEL_WIDTH_M, 0.5 + float(cz) / GEL_HEIGHT_M)
        return TactileContact(depth_mm=depth, shear_mm=shear, center=center, radius=0.22)

    def _make_snapshot(self, t_ns: int, contact: TactileContact | None) -> WorldSnapshot:
        return WorldSnapshot(
            t_ns=t_ns,
            joints=self._joints.copy(),
            joint_velocities=self._velocities.copy(),
            link_poses=link_poses(self._joints),
            tcp_pose=tcp_pose(self._joints),
            # a yielding chip lets the motor close on into it: the gripper reports (and the cameras show) the
            # motor's position, so neither a contact nor a chip's width shows anywhere but on the gel
            gripper_position=float(self._motor if self._physics.yields else self._gripper),
            gripper_target=float(self._gripper_target),
            chip_pose=self._chip.copy(),
            chip_size=self._chip_size(),
            chip_grip_width_m=self._physics.grip_width_m,
            chip_grasped=self._grasp_offset is not None,
            chip_crushed=self._crushed,
            chip_dropped=self._dropped,
            plate_position=self._plate.copy(),
            plate_radius=PLATE_RADIUS,
            contact=contact,
        )

    def step_for_test(self, seconds: float) -> WorldSnapshot:
        """Advance the physics synchronously (no thread), for tests and offline scripts."""
        dt = 1.0 / PHYSICS_HZ
        t = self._snapshot.t_ns
        with self._stepped:
            for _ in range(round(seconds * PHYSICS_HZ)):
                contact = self._step(dt)
                t += int(dt * 1e9)
                self._snapshot = self._make_snapshot(t, contact)
            self._stepped.notify_all()
        return self._snapshot


def _or(width_units: float | None, fallback: float) -> float:
    return fallback if width_units is None else width_units
