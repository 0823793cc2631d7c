"""The Record view's 3D scene on a real in-process viser server, without a browser."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser
from viser import _messages
from viser.infra import ClientId

from collect.geometry import quat_xyzw_to_matrix, rpy_matrix
from collect.kinematics import DEFAULT_WORKSPACE, HOME_JOINTS, JOINT_LIMITS, link_poses, tcp_pose
from web.scene import (
    ARM_LINKS,
    GRIPPER_LINKS,
    ArmScene,
    MeshFolderError,
    find_mesh_files,
    gripper_link_poses,
    load_stl,
)

MESH_NAMES = (
    *(f"arm/{name}.stl" for name in ARM_LINKS),
    "gripper/base_link.stl",
    *(f"gripper/{name}.stl" for name in GRIPPER_LINKS),
)


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        yield server
    finally:
        server.stop()


def _rotation(handle: viser.SceneNodeHandle) -> np.ndarray:
    w, x, y, z = np.asarray(handle.wxyz, dtype=float)
    return quat_xyzw_to_matrix(np.array([x, y, z, w]))


def _assert_pose(handle: viser.SceneNodeHandle, pose: np.ndarray) -> None:
    np.testing.assert_allclose(handle.position, pose[:3, 3], atol=1e-6)
    np.testing.assert_allclose(_rotation(handle), pose[:3, :3], atol=1e-6)


def _tetrahedron_stl() -> bytes:
    corners = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], dtype=np.float32)
    triangles = ((0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3))
    body = b"".join(
        struct.pack("<3f", 0.0, 0.0, 0.0) + corners[list(t)].tobytes() + struct.pack("<H", 0)
        for t in triangles
    )
    return b"tetrahedron".ljust(80, b" ") + struct.pack("<I", len(triangles)) + body


def _mesh_folder(root: Path) -> Path:
    for name in MESH_NAMES:
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(_tetrahedron_stl())
    return root


def _joint_vectors() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    random = [
        rng.uniform(np.maximum(JOINT_LIMITS[:, 0], -3.0), np.minimum(JOINT_LIMITS[:, 1], 3.0))
        for _ in range(4)
    ]
    return [np.array(HOME_JOINTS), np.zeros(6), np.array([0.5, -0.3, -1.2, 1.0, 0.7, -2.0]), *random]


def _drag(server: viser.ViserServer, name: str, position: np.ndarray, rotation: np.ndarray) -> None:
    """Feed the server the message a browser sends while the operator drags the gizmo, and wait for it."""
    from collect.geometry import matrix_to_quat_xyzw

    x, y, z, w = matrix_to_quat_xyzw(rotation)
    message = _messages.TransformControlsUpdateMessage(
        name=name, wxyz=(w, x, y, z), position=(float(position[0]), float(position[1]), float(position[2]))
    )
    incoming = server._websock_server._handle_incoming_message(ClientId(0), message)
    asyncio.run_coroutine_threadsafe(incoming, server.get_event_loop()).result(timeout=10)


def test_links_follow_forward_kinematics(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    assert set(scene.frames) == {*ARM_LINKS, "left_finger", "right_finger"}
    for joints in _joint_vectors():
        assert scene.update(joints, 500.0)
        expected = link_poses(joints)
        for name, pose in zip(ARM_LINKS, expected, strict=True):
            node = server.scene.get_handle_by_name(f"/record/arm/{name}")
            assert node is scene.frames[name]
            _assert_pose(node, pose)
        fingers = gripper_link_poses(expected[6], 500.0)
        for name in ("left_finger", "right_finger"):
            _assert_pose(scene.frames[name], fingers[name])
    # nothing changed: nothing is sent
    assert not scene.update(joints, 500.0)
    assert scene.update(joints, 499.0)


def test_update_rejects_bad_joints(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    with pytest.raises(ValueError, match="6 finite angles"):
        scene.update(np.zeros(7), 0.0)
    with pytest.raises(ValueError, match="6 finite angles"):
        scene.update(np.array([0, 0, np.nan, 0, 0, 0]), 0.0)


def test_fingers_follow_the_gripper_position(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    flange = link_poses(HOME_JOINTS)[6]
    gaps = []
    for gripper in (850.0, 600.0, 300.0, 0.0):
        scene.update(HOME_JOINTS, gripper)
        left, right = scene.frames["left_finger"], scene.frames["right_finger"]
        # in the flange frame: the fingers stay parallel to the palm, mirror images across its middle
        left_local = flange[:3, :3].T @ (left.position - flange[:3, 3])
        right_local = flange[:3, :3].T @ (right.position - flange[:3, 3])
        np.testing.assert_allclose(_rotation(left), flange[:3, :3], atol=1e-6)
        np.testing.assert_allclose(left_local * [1, -1, 1], right_local, atol=1e-9)
        # the finger joints sit 26 mm outboard of the pads, which stand gripper / 10 mm apart
        pad_gap = left_local[1] - right_local[1] - 2 * 0.026
        assert pad_gap == pytest.approx(gripper * 1e-4, abs=1e-9)
        gaps.append(pad_gap)
    assert gaps == sorted(gaps, reverse=True)
    assert gaps[0] == pytest.approx(0.085)


def test_mesh_folder_replaces_the_primitives(server: viser.ViserServer, tmp_path: Path) -> None:
    scene = ArmScene(server, meshes=_mesh_folder(tmp_path))
    assert set(scene.frames) == {*ARM_LINKS, *GRIPPER_LINKS}
    for part in (*ARM_LINKS, *GRIPPER_LINKS):
        mesh = server.scene.get_handle_by_name(f"/record/arm/{part}/mesh_{part}")
        assert isinstance(mesh, viser.MeshHandle), part
        assert mesh.vertices.shape == (4, 3) and mesh.faces.shape == (4, 3)
    assert isinstance(
        server.scene.get_handle_by_name("/record/arm/link6/mesh_gripper_base"), viser.MeshHandle
    )
    assert server.scene.get_handle_by_name("/record/arm/link1/p3") is None  # no primitives beside the meshes

    joints = np.array([0.2, -0.4, -0.9, 0.3, 1.1, -0.5])
    scene.update(joints, 200.0)
    poses = link_poses(joints)
    for name, pose in zip(ARM_LINKS, poses, strict=True):
        _assert_pose(scene.frames[name], pose)
    for name, pose in gripper_link_poses(poses[6], 200.0).items():
        _assert_pose(scene.frames[name], pose)


def test_mesh_folder_accepts_upper_case_suffixes_and_a_flat_folder(tmp_path: Path) -> None:
    for name in MESH_NAMES:
        (tmp_path / Path(name).name.replace(".stl", ".STL")).write_bytes(_tetrahedron_stl())
    found = find_mesh_files(tmp_path)
    assert found["link3"] == tmp_path / "link3.STL"
    assert found["gripper_base"] == tmp_path / "base_link.STL"


def test_mesh_folder_missing_a_file_names_it(server: viser.ViserServer, tmp_path: Path) -> None:
    folder = _mesh_folder(tmp_path / "xarm")
    (folder / "gripper" / "left_finger.stl").unlink()
    with pytest.raises(MeshFolderError) as caught:
        ArmScene(server, meshes=folder)
    message = str(caught.value)
    assert str(folder) in message and "left_finger.stl" in message
    assert server.scene.get_handle_by_name("/record") is None  # nothing half-built is left in the scene

    with pytest.raises(MeshFolderError, match="does not exist"):
        ArmScene(server, meshes=tmp_path / "nowhere")


def test_load_stl_reads_binary_and_ascii(tmp_path: Path) -> None:
    binary = tmp_path / "tet.stl"
    binary.write_bytes(_tetrahedron_stl())
    vertices, faces = load_stl(binary)
    assert vertices.shape == (4, 3) and faces.shape == (4, 3)
    ascii_stl = tmp_path / "tri.stl"
    ascii_stl.write_text(
        "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\n"
        "endfacet\nendsolid t\n"
    )
    vertices, faces = load_stl(ascii_stl)
    assert vertices.shape == (3, 3) and sorted(faces[0].tolist()) == [0, 1, 2]
    np.testing.assert_allclose(vertices[faces[0]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\x00" * 10)
    with pytest.raises(ValueError, match=r"bad\.stl"):
        load_stl(bad)


def test_dragging_the_gizmo_calls_back_with_a_base_frame_pose(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    received: list[tuple[np.ndarray, np.ndarray]] = []
    scene.on_target(lambda position, rotation, client: received.append((position, rotation)))

    rotation = rpy_matrix(np.pi, 0.2, 0.3)
    _drag(server, "/record/target", np.array([0.4, 0.1, 0.2]), rotation)
    assert len(received) == 1
    np.testing.assert_allclose(received[0][0], [0.4, 0.1, 0.2], atol=1e-9)
    np.testing.assert_allclose(received[0][1], rotation, atol=1e-6)

    # dragged below the table: the callback gets the clamped target and the gizmo snaps back onto it
    _drag(server, "/record/target", np.array([0.4, 0.1, -0.05]), rotation)
    expected = np.array([0.4, 0.1, DEFAULT_WORKSPACE.z_min])
    np.testing.assert_allclose(received[1][0], expected, atol=1e-9)
    target = server.scene.get_handle_by_name("/record/target")
    assert target is not None
    np.testing.assert_allclose(target.position, expected, atol=1e-9)
    np.testing.assert_allclose(scene.target[0], expected, atol=1e-9)


def test_set_target_moves_the_gizmo_without_calling_back(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    received: list[np.ndarray] = []
    scene.on_target(lambda position, rotation, client: received.append(position))
    home = tcp_pose(HOME_JOINTS)
    np.testing.assert_allclose(scene.target[0], home[:3, 3], atol=1e-9)

    rotation = rpy_matrix(np.pi, 0.0, 0.5)
    shown = scene.set_target(np.array([0.45, -0.2, 0.15]), rotation)
    np.testing.assert_allclose(shown, [0.45, -0.2, 0.15])
    position, held_rotation = scene.target
    np.testing.assert_allclose(position, [0.45, -0.2, 0.15], atol=1e-9)
    np.testing.assert_allclose(held_rotation, rotation, atol=1e-6)
    # out of the workspace: clamped onto its edge
    np.testing.assert_allclose(scene.set_target(np.array([2.0, 0.0, 0.2]), rotation), [0.7, 0.0, 0.2])
    # a no-op round trip through the event loop: any callback would have run by now
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0), server.get_event_loop()).result(timeout=10)
    assert received == []
    with pytest.raises(ValueError, match="rotation matrix"):
        scene.set_target(np.zeros(3) + 0.3, np.eye(3) * 2.0)


def test_objects_follow_the_world(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    chip = server.scene.get_handle_by_name("/record/chip")
    plate = server.scene.get_handle_by_name("/record/plate")
    assert isinstance(chip, viser.BoxHandle) and isinstance(plate, viser.CylinderHandle)
    assert not chip.visible and not plate.visible

    chip_pose = np.eye(4)
    chip_pose[:3, :3] = rpy_matrix(0.0, 0.0, 0.4)
    chip_pose[:3, 3] = (0.4, 0.1, 0.003)
    scene.update_objects(chip_pose, (0.05, 0.035, 0.006), np.array([0.5, -0.25, 0.0]), 0.09)
    assert chip.visible and plate.visible
    _assert_pose(chip, chip_pose)
    assert tuple(chip.dimensions) == pytest.approx((0.05, 0.035, 0.006))
    np.testing.assert_allclose(plate.position, [0.5, -0.25, 0.006])
    assert plate.radius == pytest.approx(0.09)

    scene.update_objects(chip_pose, (0.04, 0.03, 0.005), np.array([0.45, -0.2, 0.0]), 0.07)
    assert tuple(chip.dimensions) == pytest.approx((0.04, 0.03, 0.005))
    assert plate.radius == pytest.approx(0.07)


def test_remove_and_visibility(server: viser.ViserServer) -> None:
    scene = ArmScene(server)
    scene.visible = False
    assert not scene.visible
    scene.remove()
    assert server.scene.get_handle_by_name("/record/arm/link3") is None
    assert server.scene.get_handle_by_name("/record/target") is None
