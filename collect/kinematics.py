"""xArm6 kinematics, shared by the simulator and the arm driver.

From UFACTORY's published chain (see ../shared/xarm6/xarm6.yaml; numbers in metres and radians).

Each joint's child frame sits at `origin` (xyz, then fixed-axis rpy) in its parent, then turns about its local
z by the joint angle. At all-zero joints the flange is at (0.207, 0, 0.112) m, tool z pointing down.

Besides forward kinematics this module holds the TCP Jacobian, a damped-least-squares IK meant for 30-100 Hz
teleop from a nearby seed, joint-limit checks, and the tabletop workspace the TCP must stay in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collect.geometry import rpy_matrix, transform

JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")

# (xyz, rpy) of each joint origin in its parent link frame
_JOINT_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.267), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0)),
    ((0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0)),
    ((0.0775, 0.3425, 0.0), (-1.5708, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (1.5708, 0.0, 0.0)),
    ((0.076, 0.097, 0.0), (-1.5708, 0.0, 0.0)),
)
_ORIGIN_TRANSFORMS = tuple(transform(rpy_matrix(*rpy), xyz) for xyz, rpy in _JOINT_ORIGINS)
# Stacked copies so one call builds all six joint transforms at once: the IK runs FK at up to 100 Hz times
# several iterations, and per-joint numpy calls would dominate its runtime.
_ORIGIN_STACK = np.stack(_ORIGIN_TRANSFORMS)  # (6, 4, 4)
_ORIGIN_X = _ORIGIN_STACK[:, :3, 0].copy()  # (6, 3)
_ORIGIN_Y = _ORIGIN_STACK[:, :3, 1].copy()  # (6, 3)

JOINT_LIMITS = np.array(
    [
        [-6.283185, 6.283185],
        [-2.059, 2.0944],
        [-3.927, 0.19198],
        [-6.283185, 6.283185],
        [-1.69297, 3.141593],
        [-6.283185, 6.283185],
    ]
)
TCP_OFFSET = transform(np.eye(3), [0.0, 0.0, 0.172])  # gripper TCP (between the finger pads) in link6
_TCP_Z = float(TCP_OFFSET[2, 3])

_TWO_PI = 2.0 * np.pi


def _chain(joints: np.ndarray) -> np.ndarray:
    """Poses (7, 4, 4) of link_base, link1 .. link6 in the base frame."""
    q = np.asarray(joints, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"expected 6 joint angles, got shape {q.shape}")
    c = np.cos(q)[:, None]
    s = np.sin(q)[:, None]
    # origin @ Rz(q): only the first two rotation columns change
    local = _ORIGIN_STACK.copy()
    local[:, :3, 0] = c * _ORIGIN_X + s * _ORIGIN_Y
    local[:, :3, 1] = c * _ORIGIN_Y - s * _ORIGIN_X
    poses = np.empty((7, 4, 4))
    poses[0] = np.eye(4)
    for i in range(6):
        poses[i + 1] = poses[i] @ local[i]
    return poses


def _tcp_from_chain(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TCP position (3,) and rotation (3, 3) from the chain; TCP_OFFSET is a pure z translation."""
    flange = poses[6]
    return flange[:3, 3] + _TCP_Z * flange[:3, 2], flange[:3, :3]


def _jacobian_from_chain(poses: np.ndarray, tcp_position: np.ndarray) -> np.ndarray:
    # joint i turns link i about its own z axis, so that axis and origin are taken from link i's pose
    axes = poses[1:, :3, 2]  # (6, 3)
    lever = tcp_position - poses[1:, :3, 3]  # (6, 3)
    jac = np.empty((6, 6))
    jac[0] = axes[:, 1] * lever[:, 2] - axes[:, 2] * lever[:, 1]
    jac[1] = axes[:, 2] * lever[:, 0] - axes[:, 0] * lever[:, 2]
    jac[2] = axes[:, 0] * lever[:, 1] - axes[:, 1] * lever[:, 0]
    jac[3:] = axes.T
    return jac


def link_poses(joints: np.ndarray) -> tuple[np.ndarray, ...]:
    """Poses (4x4, base frame) of link_base, link1 .. link6: seven entries."""
    return tuple(_chain(joints))


def flange_pose(joints: np.ndarray) -> np.ndarray:
    """Pose of link6, the tool flange (4x4, base frame)."""
    return _chain(joints)[6]


def tcp_pose(joints: np.ndarray) -> np.ndarray:
    """Pose of the gripper TCP (4x4, base frame)."""
    return flange_pose(joints) @ TCP_OFFSET


def jacobian(joints: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (6, 6) of the TCP in the base frame.

    Rows 0-2 map joint velocities (rad/s) to TCP linear velocity (m/s), rows 3-5 to angular velocity (rad/s);
    column i is (z_i x (p_tcp - o_i), z_i) with z_i, o_i the axis and origin of joint i.
    """
    poses = _chain(joints)
    position, _ = _tcp_from_chain(poses)
    return _jacobian_from_chain(poses, position)


# ----------------------------------------------------------------------------------------------------------
# joint limits


def _format_angle(value: float) -> str:
    return f"{value:+.4f} rad ({np.degrees(value):+.1f} deg)"


def joint_limit_violations(joints: np.ndarray) -> list[str]:
    """One operator-readable line per joint outside JOINT_LIMITS (or not finite); empty when all are fine."""
    q = np.asarray(joints, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"expected 6 joint angles, got shape {q.shape}")
    problems: list[str] = []
    for name, value, (lower, upper) in zip(JOINT_NAMES, q, JOINT_LIMITS, strict=True):
        if not np.isfinite(value):
            problems.append(f"{name} is {value}, not a finite angle")
        elif value < lower:
            problems.append(
                f"{name} = {_format_angle(value)} is below its lower limit {_format_angle(lower)}"
            )
        elif value > upper:
            problems.append(
                f"{name} = {_format_angle(value)} is above its upper limit {_format_angle(upper)}"
            )
    return problems


def within_joint_limits(joints: np.ndarray) -> bool:
    """True when every joint is finite and inside JOINT_LIMITS (bounds included)."""
    return not joint_limit_violations(joints)


# ----------------------------------------------------------------------------------------------------------
# inverse kinematics


class IKError(ValueError):
    """The IK could not reach the target; the message gives the residual and any joint held at a limit."""

    def __init__(
        self,
        message: str,
        *,
        joints: np.ndarray,
        position_residual_m: float,
        rotation_residual_rad: float,
        limited_joints: tuple[str, ...],
    ) -> None:
        super().__init__(message)
        # the best iterate found (in limits), for callers that would rather go part of the way
        self.joints = joints
        self.position_residual_m = position_residual_m
        self.rotation_residual_rad = rotation_residual_rad
        self.limited_joints = limited_joints  # joints that sat on a limit at the end


def _pose_error(
    position: np.ndarray, rotation: np.ndarray, target_position: np.ndarray, target_rotation: np.ndarray
) -> np.ndarray:
    """Stacked (6,) error: target minus current position (m), then the base-frame rotation vector (rad)."""
    error = np.empty(6)
    error[:3] = target_position - position
    r = target_rotation @ rotation.T
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    cos = min(1.0, max(-1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) * 0.5))
    angle = float(np.arccos(cos))
    sin = np.sin(angle)
    if angle < 1e-6:
        error[3:] = 0.5 * axis
    elif sin < 1e-6:
        # the antisymmetric part vanishes near 180 degrees: take the axis from the symmetric part
        k = int(np.argmax(np.diag(r)))
        v = r[:, k] + np.eye(3)[k]
        error[3:] = angle * v / np.linalg.norm(v)
    else:
        error[3:] = angle / (2.0 * sin) * axis
    return error


def ik(
    target: np.ndarray,
    seed: np.ndarray,
    *,
    pos_tol: float = 1e-5,
    rot_tol: float = 1e-4,
    max_iters: int = 100,
) -> np.ndarray:
    """Joint angles (6,) that put the TCP at `target` (4x4, base frame), found by iterating from `seed`.

    Levenberg-Marquardt style damped least squares: the damping grows with the squared error (so it is
    large far from the target and near singularities, and vanishes at convergence for a quadratic finish),
    and its scale adapts, shrinking after a step that lowers the error and growing after one that does not.
    Every iterate is clamped to JOINT_LIMITS; a joint the step would push through a limit is pinned there
    and the step is re-solved for the others. Because the iteration moves continuously from the seed, and
    the full-turn joints are finally shifted by whole turns towards the seed, the answer is the solution
    closest to the seed rather than an arbitrary branch. It is a local method: a target reachable only on
    another branch (say with the wrist flipped) raises IKError. A seed outside the limits is clamped first.

    Converged means a position error below `pos_tol` (m) and a rotation error below `rot_tol` (rad).
    Raises IKError (a ValueError) with the remaining residual when that is not reached in `max_iters`.
    """
    target = np.asarray(target, dtype=float)
    if target.shape != (4, 4) or not np.all(np.isfinite(target)):
        raise ValueError(f"target must be a finite 4x4 pose, got shape {target.shape}")
    seed = np.asarray(seed, dtype=float)
    if seed.shape != (6,) or not np.all(np.isfinite(seed)):
        raise ValueError(f"seed must be 6 finite joint angles, got shape {seed.shape}")
    lower, upper = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    target_position, target_rotation = target[:3, 3], target[:3, :3]

    start = np.clip(seed, lower, upper)
    q = start
    poses = _chain(q)
    position, rotation = _tcp_from_chain(poses)
    error = _pose_error(position, rotation, target_position, target_rotation)
    cost = float(error @ error)
    damping_scale = 0.1  # damping = scale * cost + floor; the floor keeps the solve regular at singularities
    damping_floor = 1e-12
    limit_hit = False
    identity = np.eye(6)

    for _ in range(max_iters):
        if np.linalg.norm(error[:3]) < pos_tol and np.linalg.norm(error[3:]) < rot_tol:
            return _nearest_turn(q, start)
        jac = _jacobian_from_chain(poses, position)
        normal = jac.T @ jac
        gradient = jac.T @ error
        damping = damping_scale * cost + damping_floor
        step = np.linalg.solve(normal + damping * identity, gradient)
        proposal = q + step
        pinned = (proposal < lower) | (proposal > upper)
        if pinned.any():
            limit_hit = True
            # pin those joints on their limit and let the free ones make up for them
            step[pinned] = np.clip(proposal, lower, upper)[pinned] - q[pinned]
            free = ~pinned
            if free.any():
                free_jac = jac[:, free]
                rest = error - jac[:, pinned] @ step[pinned]
                step[free] = np.linalg.solve(
                    free_jac.T @ free_jac + damping * np.eye(int(free.sum())), free_jac.T @ rest
                )
            proposal = np.clip(q + step, lower, upper)
        new_poses = _chain(proposal)
        new_position, new_rotation = _tcp_from_chain(new_poses)
        new_error = _pose_error(new_position, new_rotation, target_position, target_rotation)
        new_cost = float(new_error @ new_error)
        if new_cost < cost:
            q, poses, position, error, cost = proposal, new_poses, new_position, new_error, new_cost
            damping_scale = max(damping_scale * 0.2, 1e-9)
        else:
            damping_scale *= 8.0
            if damping_scale > 1e9:
                break  # no step lowers the error: a local minimum short of the target

    if np.linalg.norm(error[:3]) < pos_tol and np.linalg.norm(error[3:]) < rot_tol:
        return _nearest_turn(q, start)
    at_limit = tuple(
        name for name, value, lo, hi in zip(JOINT_NAMES, q, lower, upper, strict=True) if value in (lo, hi)
    )
    position_residual = float(np.linalg.norm(error[:3]))
    rotation_residual = float(np.linalg.norm(error[3:]))
    if at_limit:
        held = "held at its limit" if len(at_limit) == 1 else "held at their limits"
        limit_note = f"joint limit hit: {', '.join(at_limit)} {held}"
    elif limit_hit:
        limit_note = "a joint limit was touched on the way, none held at the end"
    else:
        limit_note = "no joint limit hit"
    raise IKError(
        f"IK did not reach the target: {position_residual * 1e3:.1f} mm and "
        f"{np.degrees(rotation_residual):.2f} deg left (tolerance {pos_tol * 1e3:g} mm, "
        f"{np.degrees(rot_tol):.3g} deg); {limit_note}. The target is out of reach from this seed.",
        joints=q,
        position_residual_m=position_residual,
        rotation_residual_rad=rotation_residual,
        limited_joints=at_limit,
    )


def _nearest_turn(q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Shift each joint by whole turns towards `reference` where the limits allow: the pose is unchanged."""
    turns = np.round((reference - q) / _TWO_PI)
    shifted = q + turns * _TWO_PI
    inside = (shifted >= JOINT_LIMITS[:, 0]) & (shifted <= JOINT_LIMITS[:, 1])
    return np.where(inside, shifted, q)


HOME_TCP_POSITION = (0.35, 0.0, 0.25)  # m, base frame: above the middle of the table, tool pointing down
# Solved with ik() for HOME_TCP_POSITION and rotation rpy (pi, 0, 0) (tool z = -base z, tool x = base x) from
# the zero pose, then rounded: elbow up, J2 -25.9 deg, J3 -46.9 deg, J5 72.8 deg, far from every limit.
HOME_JOINTS = np.array([0.0, -0.4519, -0.8186, 0.0, 1.2704, 0.0])
HOME_JOINTS.setflags(write=False)  # a shared constant: callers copy it before changing it


# ----------------------------------------------------------------------------------------------------------
# workspace

# Points on the boundary count as inside; a nanometre of slack absorbs the rounding of clamp's own output.
_WORKSPACE_SLACK = 1e-9


@dataclass(frozen=True)
class Workspace:
    """Where the TCP may go: an axis-aligned box in the base frame minus a vertical cylinder around the base.

    The table top is z = 0 in the base frame, so `z_min` is the TCP's clearance over the table.
    """

    x_min: float = 0.15  # m, nearest reach in front of the base
    x_max: float = 0.70  # m, farthest reach (the xArm6 reaches ~0.7 m with the gripper)
    y_min: float = -0.45  # m, right edge of the table area (seen from behind the arm)
    y_max: float = 0.45  # m, left edge
    z_min: float = 0.005  # m, TCP clearance over the table top (z = 0)
    z_max: float = 0.60  # m, highest TCP position
    min_radius: float = 0.15  # m, horizontal distance from the base axis that keeps the TCP off the column

    def __post_init__(self) -> None:
        for axis in "xyz":
            low, high = getattr(self, f"{axis}_min"), getattr(self, f"{axis}_max")
            if not low < high:
                raise ValueError(f"Workspace {axis}_min ({low}) must be below {axis}_max ({high}): swap them")
        if self.min_radius < 0:
            raise ValueError(f"Workspace min_radius ({self.min_radius}) must be >= 0")
        corners = [(x, y) for x in (self.x_min, self.x_max) for y in (self.y_min, self.y_max)]
        if max(np.hypot(x, y) for x, y in corners) < self.min_radius:
            raise ValueError(
                f"Workspace min_radius ({self.min_radius} m) excludes the whole box: lower it or move the box"
            )

    def violations(self, p: np.ndarray) -> list[str]:
        """One operator-readable line per constraint the TCP position `p` (3,) breaks; empty when inside."""
        x, y, z = _as_point(p)
        problems: list[str] = []
        if not np.all(np.isfinite((x, y, z))):
            return [f"TCP position ({x}, {y}, {z}) is not finite"]
        checks = (
            ("x", x, self.x_min, self.x_max, "behind the near limit", "beyond the far limit"),
            ("y", y, self.y_min, self.y_max, "right of the limit", "left of the limit"),
            ("z", z, self.z_min, self.z_max, "below the table clearance", "above the ceiling"),
        )
        for axis, value, low, high, low_text, high_text in checks:
            if value < low - _WORKSPACE_SLACK:
                problems.append(
                    f"TCP {axis} = {value:.3f} m is {low_text} {low:.3f} m ({(low - value) * 1e3:.0f} mm)"
                )
            elif value > high + _WORKSPACE_SLACK:
                problems.append(
                    f"TCP {axis} = {value:.3f} m is {high_text} {high:.3f} m ({(value - high) * 1e3:.0f} mm)"
                )
        radius = float(np.hypot(x, y))
        if radius < self.min_radius - _WORKSPACE_SLACK:
            problems.append(
                f"TCP is {radius:.3f} m from the base axis, inside the {self.min_radius:.3f} m keep-out "
                f"around the base column"
            )
        return problems

    def contains(self, p: np.ndarray) -> bool:
        """True when the TCP position `p` (3,) is inside the workspace (boundary included)."""
        return not self.violations(p)

    def clamp(self, p: np.ndarray) -> np.ndarray:
        """The point of the workspace nearest to `p` (3,); `p` itself when it is inside."""
        x, y, z = _as_point(p)
        boxed = np.array(
            [
                min(max(x, self.x_min), self.x_max),
                min(max(y, self.y_min), self.y_max),
                min(max(z, self.z_min), self.z_max),
            ]
        )
        if np.hypot(boxed[0], boxed[1]) >= self.min_radius:
            return boxed
        # The nearest box point lies in the keep-out, so the nearest allowed point lies on the keep-out
        # cylinder (within the box): the radial projection if the box holds it, else an end of the arc
        # the box cuts out of the circle, whichever is nearer.
        r = self.min_radius
        norm = float(np.hypot(x, y))
        if norm > 1e-12:
            direction = np.array([x, y]) / norm
        else:
            centre = np.array([self.x_min + self.x_max, self.y_min + self.y_max]) / 2.0
            centre_norm = float(np.linalg.norm(centre))
            direction = centre / centre_norm if centre_norm > 1e-12 else np.array([1.0, 0.0])
        candidates = [r * direction]
        for value in (self.x_min, self.x_max):
            if abs(value) <= r:
                h = np.sqrt(r * r - value * value)
                candidates += [np.array([value, h]), np.array([value, -h])]
        for value in (self.y_min, self.y_max):
            if abs(value) <= r:
                h = np.sqrt(r * r - value * value)
                candidates += [np.array([h, value]), np.array([-h, value])]
        inside = [
            c
            for c in candidates
            if self.x_min - _WORKSPACE_SLACK <= c[0] <= self.x_max + _WORKSPACE_SLACK
            and self.y_min - _WORKSPACE_SLACK <= c[1] <= self.y_max + _WORKSPACE_SLACK
        ]
        best = min(inside, key=lambda c: float(np.hypot(c[0] - x, c[1] - y)))
        return np.array([best[0], best[1], boxed[2]])


def _as_point(p: np.ndarray) -> tuple[float, float, float]:
    point = np.asarray(p, dtype=float)
    if point.shape != (3,):
        raise ValueError(f"expected a 3-D position, got shape {point.shape}")
    return float(point[0]), float(point[1]), float(point[2])


DEFAULT_WORKSPACE = Workspace()


# ----------------------------------------------------------------------------------------------------------
# per-command limits, shared by the simulated and the real arm drivers

# The final checks allow for the IK's own tolerance (its answer may sit ~10 um from the clamped target).
_STEP_SLACK_M = 2e-5
_WORKSPACE_SLACK_M = 1e-4


def clamp_tcp_step(
    current: np.ndarray,
    target: np.ndarray,
    *,
    max_step_m: float | None,
    workspace: Workspace | None = None,
) -> np.ndarray:
    """The TCP position (3,) to command toward `target` from the measured `current` (both m, base frame).

    `target` is clamped into `workspace` (DEFAULT_WORKSPACE when None), then the step from `current` is cut to
    `max_step_m` (None: uncut). The step limit always holds. From inside the workspace the result stays inside:
    where the straight step would cut through the keep-out around the base column, the nearest workspace point
    within reach is taken, or `current` (hold) if there is none. From outside (the operator moved the arm there
    by hand) the arm heads straight back toward the workspace.
    """
    space = DEFAULT_WORKSPACE if workspace is None else workspace
    here = np.asarray(current, dtype=float).reshape(3)
    goal = space.clamp(np.asarray(target, dtype=float).reshape(3))
    step = goal - here
    norm = float(np.linalg.norm(step))
    if max_step_m is not None and norm > max_step_m:
        goal = here + step * (max_step_m / norm)
    if space.contains(goal) or not space.contains(here):
        return goal
    inside = space.clamp(goal)
    if max_step_m is None or float(np.linalg.norm(inside - here)) <= max_step_m:
        return inside
    return here.copy()


def _distance_outside(workspace: Workspace, p: np.ndarray) -> float:
    return float(np.linalg.norm(p - workspace.clamp(p)))


def limit_joint_step(
    current: np.ndarray,
    target: np.ndarray,
    *,
    max_joint_step_rad: float | None = None,
    max_step_m: float | None = None,
    workspace: Workspace | None = DEFAULT_WORKSPACE,
) -> np.ndarray:
    """The joint target (6,) to command toward `target` from the measured `current` joints (rad).

    `target` is clipped to JOINT_LIMITS, then the whole step is scaled down (all joints together, so the arm stays
    on the straight joint-space line) until no joint moves more than `max_joint_step_rad`, the TCP moves no more
    than `max_step_m`, and the TCP stays inside `workspace` (when the arm is already outside: gets no farther
    out). None disables a limit. With every limit met this is the clipped target itself; with none of the step
    allowed it is `current`. Both arm drivers call this last, just before sending, so the simulated and the
    real arm refuse the same things.
    """
    lower, upper = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    here = np.asarray(current, dtype=float).reshape(6)
    goal = np.clip(np.asarray(target, dtype=float).reshape(6), lower, upper)
    delta = goal - here
    scale = 1.0
    if max_joint_step_rad is not None:
        biggest = float(np.max(np.abs(delta)))
        if biggest > max_joint_step_rad:
            scale = max_joint_step_rad / biggest
    if max_step_m is not None or workspace is not None:
        p_here = tcp_pose(here)[:3, 3]
        out_here = 0.0 if workspace is None else _distance_outside(workspace, p_here)

        def allowed(s: float, slack: float) -> bool:
            p = tcp_pose(here + s * delta)[:3, 3]
            if (
                max_step_m is not None
                and float(np.linalg.norm(p - p_here)) > max_step_m + slack * _STEP_SLACK_M
            ):
                return False
            return (
                workspace is None or _distance_outside(workspace, p) <= out_here + slack * _WORKSPACE_SLACK_M
            )

        if not allowed(scale, 1.0):
            # bisect for the largest fraction meeting the limits exactly: at one command's scale the TCP path is
            # nearly straight, so the allowed fractions form an interval from 0
            low, high = 0.0, scale
            for _ in range(20):
                mid = 0.5 * (low + high)
                low, high = (mid, high) if allowed(mid, 0.0) else (low, mid)
            scale = low
    return goal if scale == 1.0 else here + scale * delta
