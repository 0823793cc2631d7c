"""xArm6 kinematics: FK against the SDK's zero pose, the Jacobian against finite differences, IK round trips,
joint-limit and workspace checks."""

from __future__ import annotations

import numpy as np
import pytest

from collect.geometry import rotation_error, rpy_matrix, transform
from collect.kinematics import (
    DEFAULT_WORKSPACE,
    HOME_JOINTS,
    HOME_TCP_POSITION,
    JOINT_LIMITS,
    IKError,
    Workspace,
    _nearest_turn,
    flange_pose,
    ik,
    jacobian,
    joint_limit_violations,
    link_poses,
    tcp_pose,
    within_joint_limits,
)

LOWER, UPPER = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool x along base x, tool z along -base z


def _pose_residual(joints: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    pose = tcp_pose(joints)
    position = float(np.linalg.norm(pose[:3, 3] - target[:3, 3]))
    rotation = float(np.linalg.norm(rotation_error(pose[:3, :3], target[:3, :3])))
    return position, rotation


def _workspace_configurations(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Random in-limit configurations whose TCP lies in the default workspace."""
    found: list[np.ndarray] = []
    while len(found) < count:
        joints = rng.uniform(LOWER, UPPER)
        if DEFAULT_WORKSPACE.contains(tcp_pose(joints)[:3, 3]):
            found.append(joints)
    return found


def _perturbed_seed(rng: np.random.Generator, joints: np.ndarray) -> np.ndarray:
    offset = rng.uniform(0.05, 0.1, 6) * rng.choice([-1.0, 1.0], 6)
    return np.clip(joints + offset, LOWER, UPPER)


# ----------------------------------------------------------------------------------------------------------
# forward kinematics and Jacobian


def test_zero_pose_matches_the_sdk() -> None:
    flange = flange_pose(np.zeros(6))
    np.testing.assert_allclose(flange[:3, 3], [0.207, 0.0, 0.112], atol=1e-4)
    # the yaml's 1.5708 is not exactly pi/2, hence the loose rotation tolerance
    np.testing.assert_allclose(flange[:3, :3], TOOL_DOWN, atol=1e-4)
    tcp = tcp_pose(np.zeros(6))
    np.testing.assert_allclose(tcp[:3, 3], [0.207, 0.0, 0.112 - 0.172], atol=1e-4)


def test_link_poses_chain_is_consistent() -> None:
    joints = np.array([0.3, -0.4, -0.9, 0.5, 1.1, -0.7])
    poses = link_poses(joints)
    assert len(poses) == 7
    np.testing.assert_array_equal(poses[0], np.eye(4))
    np.testing.assert_allclose(poses[1][:3, 3], [0.0, 0.0, 0.267])
    np.testing.assert_allclose(poses[-1], flange_pose(joints))
    for pose in poses:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    # turning joint 1 swings the whole arm about the base z axis
    turned = tcp_pose(joints + np.array([0.5, 0, 0, 0, 0, 0]))
    expected = transform(rpy_matrix(0.0, 0.0, 0.5), [0.0, 0.0, 0.0]) @ tcp_pose(joints)
    np.testing.assert_allclose(turned, expected, atol=1e-12)


def test_fk_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match="6 joint angles"):
        tcp_pose(np.zeros(7))


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    step = 1e-6
    for _ in range(25):
        joints = rng.uniform(LOWER, UPPER)
        numeric = np.empty((6, 6))
        for i in range(6):
            delta = np.zeros(6)
            delta[i] = step
            plus, minus = tcp_pose(joints + delta), tcp_pose(joints - delta)
            numeric[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * step)
            numeric[3:, i] = rotation_error(minus[:3, :3], plus[:3, :3]) / (2 * step)
        np.testing.assert_allclose(jacobian(joints), numeric, atol=1e-7)


# ----------------------------------------------------------------------------------------------------------
# inverse kinematics


def test_ik_round_trip_from_perturbed_seeds() -> None:
    rng = np.random.default_rng(7)
    configurations = _workspace_configurations(rng, 250)
    for joints in configurations:
        target = tcp_pose(joints)
        seed = _perturbed_seed(rng, joints)
        solution = ik(target, seed)
        position, rotation = _pose_residual(solution, target)
        assert position < 1e-5, f"{position * 1e3:.4f} mm from {joints} seeded at {seed}"
        assert rotation < 1e-4, f"{np.degrees(rotation):.4f} deg from {joints} seeded at {seed}"
        assert within_joint_limits(solution)
        # a nearby seed must lead back to the nearby solution, not to another branch
        assert np.max(np.abs(solution - joints)) < 0.3, f"jumped from {joints} to {solution}"


def test_ik_tightened_tolerances_are_met() -> None:
    joints = np.array([0.2, 0.1, -1.0, 0.3, 0.9, -0.4])
    target = tcp_pose(joints)
    solution = ik(target, joints + 0.08, pos_tol=1e-9, rot_tol=1e-9)
    position, rotation = _pose_residual(solution, target)
    assert position < 1e-9 and rotation < 1e-9


def test_ik_returns_the_seed_side_of_a_full_turn_joint() -> None:
    # joint1 at +3.1 and at -3.1 - 0.083 are the same pose; a seed at -3.1 must not jump by a whole turn
    joints = np.array([3.1, 0.1, -1.0, 0.3, 0.9, -0.4])
    seed = joints.copy()
    seed[0] = -3.1
    target = tcp_pose(joints)
    solution = ik(target, seed)
    assert solution[0] == pytest.approx(3.1 - 2 * np.pi, abs=1e-4)
    np.testing.assert_allclose(solution[1:], joints[1:], atol=1e-4)


def test_whole_turn_shift_moves_towards_the_seed_only_within_limits() -> None:
    # the safety net behind ik's answer: a whole-turn joint that ended a turn away is brought back
    solution = np.array([-0.2, 0.2, -1.0, 6.0, 0.9, -6.0])
    seed = np.array([6.2, 0.2, -1.0, -0.2, 0.9, -6.1])
    shifted = _nearest_turn(solution, seed)
    np.testing.assert_allclose(shifted, [-0.2 + 2 * np.pi, 0.2, -1.0, 6.0 - 2 * np.pi, 0.9, -6.0])
    # joint1 + 2 pi would leave the +-2 pi range, so it stays
    np.testing.assert_array_equal(
        _nearest_turn(np.array([0.5, 0, 0, 0, 0, 0.0]), np.array([6.2, 0, 0, 0, 0, 0.0]))[0], 0.5
    )


def test_ik_at_the_seed_returns_it() -> None:
    solution = ik(tcp_pose(HOME_JOINTS), HOME_JOINTS)
    np.testing.assert_array_equal(solution, HOME_JOINTS)


def test_ik_unreachable_target_raises_with_the_residual() -> None:
    target = transform(TOOL_DOWN, [2.0, 0.0, 0.3])
    with pytest.raises(IKError, match=r"\d+\.\d mm and \d+\.\d+ deg left") as caught:
        ik(target, HOME_JOINTS)
    error = caught.value
    assert error.position_residual_m > 1.0  # the arm reaches ~0.7 m, the target is 2 m out
    assert f"{error.position_residual_m * 1e3:.1f} mm" in str(error)
    assert within_joint_limits(error.joints)


def test_ik_names_the_joint_held_at_its_limit() -> None:
    # joint5 at -2.0 rad is past its -1.693 limit; from this seed the only way on is through that limit
    beyond = np.array([0.0, 0.2, -1.0, 0.0, -2.0, 0.0])
    seed = np.array([0.0, 0.2, -1.0, 0.0, -1.6, 0.0])
    with pytest.raises(IKError, match="joint limit hit: joint5") as caught:
        ik(tcp_pose(beyond), seed)
    assert caught.value.limited_joints == ("joint5",)
    assert caught.value.joints[4] == pytest.approx(LOWER[4])


def test_ik_rejects_bad_inputs() -> None:
    with pytest.raises(ValueError, match="4x4"):
        ik(np.eye(3), HOME_JOINTS)
    with pytest.raises(ValueError, match="seed"):
        ik(np.eye(4), np.zeros(5))
    nan_target = tcp_pose(HOME_JOINTS)
    nan_target[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ik(nan_target, HOME_JOINTS)


# ----------------------------------------------------------------------------------------------------------
# joint limits


def test_limit_checks_accept_in_limit_joints() -> None:
    assert joint_limit_violations(np.zeros(6)) == []
    assert within_joint_limits(HOME_JOINTS)
    assert within_joint_limits(LOWER.copy()) and within_joint_limits(UPPER.copy())


def test_limit_violations_name_the_joint_and_its_limit() -> None:
    joints = np.zeros(6)
    joints[2] = 0.5  # joint3's upper limit is 0.19198 rad (11.0 deg)
    joints[1] = -2.5  # joint2's lower limit is -2.059 rad (-118.0 deg)
    problems = joint_limit_violations(joints)
    assert len(problems) == 2
    joint2, joint3 = problems
    assert (
        joint2.startswith("joint2")
        and "below" in joint2
        and "-2.0590 rad" in joint2
        and "-118.0 deg" in joint2
    )
    assert (
        joint3.startswith("joint3")
        and "above" in joint3
        and "+0.1920 rad" in joint3
        and "+11.0 deg" in joint3
    )
    assert "+0.5000 rad (+28.6 deg)" in joint3
    assert not within_joint_limits(joints)


def test_limit_violations_flag_non_finite_joints() -> None:
    joints = np.zeros(6)
    joints[4] = np.nan
    (problem,) = joint_limit_violations(joints)
    assert problem.startswith("joint5") and "not a finite" in problem
    with pytest.raises(ValueError):
        joint_limit_violations(np.zeros(4))


# ----------------------------------------------------------------------------------------------------------
# workspace


def test_workspace_contains_and_violations() -> None:
    ws = DEFAULT_WORKSPACE
    assert ws == Workspace()
    assert ws.contains(np.array([0.35, 0.0, 0.25]))
    assert ws.contains(np.array([0.70, 0.45, 0.005]))  # the boundary is inside
    assert ws.violations(np.array([0.4, 0.1, 0.2])) == []
    (problem,) = ws.violations(np.array([0.4, 0.1, -0.02]))
    assert "z = -0.020 m" in problem and "table" in problem and "25 mm" in problem
    problems = ws.violations(np.array([0.9, -0.5, 0.7]))
    assert [p.split()[1] for p in problems] == ["x", "y", "z"]
    assert not ws.contains(np.array([0.9, 0.0, 0.3]))
    assert ws.violations(np.array([np.nan, 0.0, 0.3])) == ["TCP position (nan, 0.0, 0.3) is not finite"]


def test_workspace_keeps_the_tcp_off_the_base_column() -> None:
    around = Workspace(x_min=-0.7)  # a box that wraps around the base, so the keep-out matters
    assert not around.contains(np.array([0.05, 0.05, 0.3]))
    (problem,) = around.violations(np.array([0.05, 0.05, 0.3]))
    assert "base column" in problem and "0.071 m" in problem
    np.testing.assert_allclose(around.clamp(np.array([0.06, 0.08, 0.3])), [0.09, 0.12, 0.3])
    # on the base axis any direction is as near: clamp must still land on the keep-out circle, inside the box
    on_axis = around.clamp(np.array([0.0, 0.0, 0.3]))
    assert np.hypot(on_axis[0], on_axis[1]) == pytest.approx(0.15) and around.contains(on_axis)


def test_workspace_clamp_is_the_nearest_inside_point() -> None:
    rng = np.random.default_rng(5)
    # a workspace where the keep-out circle cuts the box's near edge, so clamp must pick arc ends too
    ws = Workspace(x_min=0.05, x_max=0.5, y_min=-0.3, y_max=0.3, z_min=0.0, z_max=0.4, min_radius=0.2)
    inside = rng.uniform([0.05, -0.3, 0.0], [0.5, 0.3, 0.4], (200_000, 3))
    inside = inside[np.hypot(inside[:, 0], inside[:, 1]) >= 0.2]
    for point in rng.uniform([-0.3, -0.5, -0.2], [0.7, 0.5, 0.6], (60, 3)):
        clamped = ws.clamp(point)
        assert ws.contains(clamped)
        np.testing.assert_allclose(ws.clamp(clamped), clamped, atol=1e-12)
        brute_force = np.min(np.linalg.norm(inside - point, axis=1))
        assert np.linalg.norm(clamped - point) <= brute_force + 1e-9
        if ws.contains(point):
            np.testing.assert_array_equal(clamped, point)
    np.testing.assert_allclose(DEFAULT_WORKSPACE.clamp(np.array([0.9, 0.6, -0.1])), [0.7, 0.45, 0.005])


def test_workspace_rejects_inconsistent_bounds() -> None:
    with pytest.raises(ValueError, match="x_min"):
        Workspace(x_min=0.8)
    with pytest.raises(ValueError, match="min_radius"):
        Workspace(min_radius=-0.1)
    with pytest.raises(ValueError, match="whole box"):
        Workspace(x_min=0.0, x_max=0.1, y_min=-0.1, y_max=0.1, min_radius=0.5)


# ----------------------------------------------------------------------------------------------------------
# home


def test_home_joints_point_the_tool_down_above_the_table() -> None:
    pose = tcp_pose(HOME_JOINTS)
    assert np.linalg.norm(pose[:3, 3] - np.array(HOME_TCP_POSITION)) < 1e-3
    assert pose[:3, 2] @ np.array([0.0, 0.0, -1.0]) > np.cos(np.radians(0.1))
    assert DEFAULT_WORKSPACE.contains(pose[:3, 3])
    # comfortably inside the limits: at least 0.3 rad (17 deg) from each
    assert np.min(np.minimum(HOME_JOINTS - LOWER, UPPER - HOME_JOINTS)) > 0.3
    # elbow up: the elbow (link3's origin) sits above the shoulder-wrist line
    poses = link_poses(HOME_JOINTS)
    shoulder, elbow, wrist = poses[2][:3, 3], poses[3][:3, 3], poses[5][:3, 3]
    along = (elbow[0] - shoulder[0]) / (wrist[0] - shoulder[0])
    assert elbow[2] > shoulder[2] + along * (wrist[2] - shoulder[2]) + 0.1
    with pytest.raises(ValueError):
        HOME_JOINTS[0] = 1.0  # shared constant, read-only
