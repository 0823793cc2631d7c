"""The simulated cameras' renderer: what changes in the image when the world changes, and robustness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from collect.kinematics import link_poses, tcp_pose
from collect.sim.render import (
    CHIP_COLOR,
    CameraModel,
    SceneRenderer,
    front_camera_pose,
    look_at,
    wrist_camera_pose,
)
from collect.sim.state import WorldSnapshot

CAMERA = CameraModel.d455_color()
# the gripper 25 cm above the table, pointing down, and one lower, closer to the chip
READY = np.array([0.0, -0.452, -0.819, 0.0, 1.27, 0.0])
LOW = np.array([0.0, 0.064, -0.879, 0.0, 0.815, 0.0])


def snapshot(
    joints: np.ndarray = READY,
    *,
    gripper: float = 850.0,
    chip_xyz: tuple[float, float, float] = (0.45, 0.05, 0.003),
    chip_yaw: float = 0.3,
) -> WorldSnapshot:
    """A plausible world with the arm at `joints` and the chip lying on the table."""
    c, s = np.cos(chip_yaw), np.sin(chip_yaw)
    chip = np.eye(4)
    chip[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    chip[:3, 3] = chip_xyz
    return WorldSnapshot.posed(joints, gripper=gripper, chip_pose=chip)


def to_pixels(pose: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Where world points (N, 3) land in the image of a camera at `pose`."""
    world_to_cam = np.linalg.inv(pose)
    pc = np.asarray(points_world, dtype=float) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    return CAMERA.project(pc)


def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 0


def test_d455_intrinsics_and_projection() -> None:
    native = CameraModel.d455_color(1280, 800)
    assert native.horizontal_fov_deg == pytest.approx(90.0, abs=0.5)
    assert native.vertical_fov_deg == pytest.approx(64.0, abs=1.0)
    vga = CameraModel.d455_color()
    assert vga.fx == vga.fy  # square pixels, as the camera: 4:3 crops the 16:10 sensor
    assert 78.0 < vga.horizontal_fov_deg < 92.0
    assert vga.vertical_fov_deg == pytest.approx(64.0, abs=1.5)
    uv = vga.project(np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 2.0], [0.0, 0.0, -1.0]]))
    assert uv[0] == pytest.approx([vga.cx, vga.cy])
    assert uv[1] == pytest.approx([vga.cx + vga.fx * 0.05, vga.cy - vga.fy * 0.1])
    assert np.isnan(uv[2]).all()


@pytest.mark.parametrize("size", [(640, 480), (320, 240)])
def test_images_are_rgb_uint8_of_the_camera_size(size: tuple[int, int]) -> None:
    camera = CameraModel.d455_color(*size)
    snap = snapshot()
    for renderer, pose in (
        (SceneRenderer(camera, static_camera=True), front_camera_pose()),
        (SceneRenderer(camera), wrist_camera_pose(snap.tcp_pose)),
    ):
        img = renderer.render(snap, pose)
        assert img.shape == (size[1], size[0], 3)
        assert img.dtype == np.uint8
        assert img.std() > 10  # a scene, not a flat colour


def test_front_camera_sees_the_task_area_arm_and_plate() -> None:
    # where the sim places the chip and the plate (world.place_scene), with margin, and the arm's reach above it
    corners = [(x, y, 0.0) for x in (0.25, 0.55) for y in (-0.3, 0.3)]
    tops = [(0.0, 0.0, 0.6), tuple(tcp_pose(READY)[:3, 3]), (0.5, -0.25, 0.0)]
    uv = to_pixels(front_camera_pose(), np.array(corners + tops))
    assert ((uv >= 0) & (uv < [CAMERA.width, CAMERA.height])).all()


@pytest.mark.parametrize("joint", [1, 5])
def test_moving_a_joint_changes_pixels_near_the_arm_only(joint: int) -> None:
    renderer = SceneRenderer(CAMERA, static_camera=True)
    pose = front_camera_pose()
    moved = READY.copy()
    moved[joint] += 0.15
    before, after = renderer.render(snapshot(READY), pose), renderer.render(snapshot(moved), pose)
    diff = changed(before, after)
    assert diff.sum() > 200
    # where the moving links and their shadows on the table can be, in either pose
    points = []
    for q in (READY, moved):
        origins = np.array([p[:3, 3] for p in link_poses(q)[joint + 1 :]] + [tcp_pose(q)[:3, 3]])
        points += [
            origins,
            origins - origins[:, 2:] * np.array([0.45, 0.3, 1.0]),
        ]  # along the renderer's light
    uv = to_pixels(pose, np.concatenate(points))
    (u0, v0), (u1, v1) = uv.min(axis=0) - 60, uv.max(axis=0) + 60
    rows, cols = np.nonzero(diff)
    inside = (cols >= u0) & (cols <= u1) & (rows >= v0) & (rows <= v1)
    assert inside.all(), f"{(~inside).sum()} changed pixels far from the arm"
    assert not diff[:, : int(max(u0, 1))].any()


def test_moving_the_chip_paints_it_where_it_went() -> None:
    renderer = SceneRenderer(CAMERA, static_camera=True)
    pose = front_camera_pose()
    old, new = (0.6, 0.3, 0.003), (0.35, -0.3, 0.003)
    before, after = (
        renderer.render(snapshot(chip_xyz=old), pose),
        renderer.render(snapshot(chip_xyz=new), pose),
    )
    (u_old, v_old), (u_new, v_new) = np.rint(to_pixels(pose, np.array([old, new]))).astype(int)
    chip_hue = np.array(CHIP_COLOR) / max(CHIP_COLOR)

    def is_chip(pixel: np.ndarray) -> bool:
        return bool(np.abs(pixel / max(pixel.max(), 1) - chip_hue).max() < 0.12)

    assert is_chip(after[v_new, u_new])
    assert not is_chip(before[v_new, u_new])
    assert is_chip(before[v_old, u_old])
    assert not is_chip(after[v_old, u_old])


def test_wrist_view_moves_with_the_tcp() -> None:
    renderer = SceneRenderer(CAMERA)
    turned = READY.copy()
    turned[0] += 0.05  # 5 cm sideways at the gripper
    images = []
    for q in (READY, turned):
        snap = snapshot(q)
        images.append(renderer.render(snap, wrist_camera_pose(snap.tcp_pose)))
    diff = changed(*images)
    assert diff.mean() > 0.05  # the grid lines slide across the whole view
    assert diff[: CAMERA.height // 2].mean() > 0.02


def test_closing_the_gripper_shows_in_the_wrist_view() -> None:
    renderer = SceneRenderer(CAMERA)
    snap_open, snap_closed = snapshot(gripper=850.0), snapshot(gripper=0.0)
    pose = wrist_camera_pose(snap_open.tcp_pose)
    opened, closed = renderer.render(snap_open, pose), renderer.render(snap_closed, pose)
    diff = changed(opened, closed)
    bottom = diff[int(CAMERA.height * 0.8) :]
    assert bottom.mean() > 0.1
    # the closed fingers meet on the tool axis, at the bottom edge of the image
    centre = (CAMERA.height - 3, CAMERA.width // 2)
    assert changed(opened[centre][None, None], closed[centre][None, None]).all()


def test_the_fingertips_and_the_chip_below_are_in_the_wrist_view() -> None:
    snap = snapshot(LOW, chip_xyz=(*tcp_pose(LOW)[:2, 3], 0.003))
    pose = wrist_camera_pose(snap.tcp_pose)
    uv = to_pixels(pose, np.array([snap.chip_pose[:3, 3], tcp_pose(LOW)[:3, 3]]))
    assert ((uv[0] > 0) & (uv[0] < [CAMERA.width, CAMERA.height])).all()  # the chip under the gripper
    assert uv[1, 1] > CAMERA.height * 0.75  # the TCP between the fingertips: near the bottom edge


@pytest.mark.parametrize(
    "pose",
    [
        look_at((0.0, 0.0, 0.05), (0.3, 0.0, 0.05)),  # inside the arm's base
        look_at((0.3, 0.0, -0.02), (0.3, 0.0, 0.5)),  # under the table, looking up through it
        look_at((0.45, 0.05, 0.006), (0.45, 0.05, -0.2)),  # on the chip, straight down
        look_at((0.3, 0.0, 0.3), (0.3, 0.0, 1.0)),  # straight up
        look_at((3.0, 0.0, 0.5), (6.0, 0.0, 0.5)),  # the scene behind the camera
        look_at(
            (0.01, 0.0, 0.2), (0.8, 0.0, 0.2)
        ),  # through the column, parts on both sides of the near plane
    ],
)
def test_cameras_inside_or_facing_away_from_geometry_render(pose: np.ndarray) -> None:
    for renderer in (SceneRenderer(CAMERA), SceneRenderer(CAMERA, static_camera=True)):
        img = renderer.render(snapshot(), pose)
        assert img.shape == (CAMERA.height, CAMERA.width, 3)


def test_random_poses_near_the_gripper_render() -> None:
    rng = np.random.default_rng(7)
    renderer = SceneRenderer(CAMERA)
    snap = snapshot(LOW, gripper=300.0)
    flange = snap.link_poses[6][:3, 3]
    for _ in range(60):
        eye = flange + rng.uniform(-0.15, 0.15, 3)
        img = renderer.render(snap, look_at(eye, eye + rng.normal(size=3)))
        assert img.shape == (CAMERA.height, CAMERA.width, 3)


def test_rendering_is_deterministic_and_the_cache_follows_the_pose() -> None:
    snap = snapshot(LOW, gripper=420.0)
    front, side = front_camera_pose(), look_at((0.4, -1.0, 0.5), (0.4, 0.0, 0.1))
    cached = SceneRenderer(CAMERA, static_camera=True)
    first = cached.render(snap, front)
    other = cached.render(snap, side)
    assert changed(first, other).mean() > 0.3
    assert np.array_equal(cached.render(snap, front), first)
    assert np.array_equal(SceneRenderer(CAMERA, static_camera=True).render(snap, front), first)
    moving = SceneRenderer(CAMERA)
    wrist = wrist_camera_pose(snap.tcp_pose)
    assert np.array_equal(moving.render(snap, wrist), moving.render(snap, wrist))
    # the cached, antialiased table shows the same scene as the cheap one
    cheap = SceneRenderer(CAMERA).render(snap, front)
    assert np.abs(cheap.astype(int) - first.astype(int)).mean() < 4.0


def test_out_of_range_gripper_and_moved_plate() -> None:
    renderer = SceneRenderer(CAMERA, static_camera=True)
    base = snapshot(gripper=2000.0)
    img = renderer.render(base, front_camera_pose())
    assert img.shape == (CAMERA.height, CAMERA.width, 3)
    renderer.render(snapshot(gripper=-50.0), front_camera_pose())
    moved = dataclasses.replace(base, plate_position=np.array([0.3, 0.3, 0.0]))
    assert changed(renderer.render(moved, front_camera_pose()), img).any()


def test_nearer_parts_hide_farther_ones() -> None:
    """The chip on the table right behind the gripper (seen from the front camera) is hidden by it."""
    pose = front_camera_pose()
    palm = (link_poses(READY)[6] @ np.array([0.0, 0.0, 0.06, 1.0]))[:3]
    ray = palm - pose[:3, 3]
    behind = pose[:3, 3] + ray * (pose[2, 3] - 0.003) / -ray[2]  # where that line of sight meets the table
    u, v = np.rint(to_pixels(pose, palm[None])[0]).astype(int)
    renderer = SceneRenderer(CAMERA, static_camera=True)
    hidden = renderer.render(snapshot(READY, chip_xyz=tuple(behind)), pose)[v, u]
    away = READY + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    seen = renderer.render(snapshot(away, chip_xyz=tuple(behind)), pose)[v, u]
    assert seen[0] > 200 and seen[2] < 90  # the chip, once the arm has swung away
    assert hidden.max() < 120  # the dark palm in front of it


def test_the_arm_casts_a_shadow_on_the_table() -> None:
    pose = front_camera_pose()
    palm = (link_poses(READY)[6] @ np.array([0.0, 0.0, 0.06, 1.0]))[:3]
    shadow = palm - palm[2] * np.array([0.45, 0.3, 1.0])  # pushed along the renderer's light onto the table
    u, v = np.rint(to_pixels(pose, shadow[None])[0]).astype(int)
    lit = SceneRenderer(CAMERA, static_camera=True, shadows=False).render(snapshot(), pose)[v, u].astype(int)
    dark = SceneRenderer(CAMERA, static_camera=True).render(snapshot(), pose)[v, u].astype(int)
    assert (dark < lit * 0.8).all()
