"""The Record view's 3D scene: the xArm6 and its gripper, the table, the chip, the plate, and the teleop gizmo.

Frames: the arm's base frame is viser's world frame, z up (viser's default, set again here). Every moving part
of the arm is a frame node at the top of the scene tree under `root`, posed in the world by forward kinematics
(`collect.kinematics`), with its visuals as children in the link's own frame. Updating the arm therefore only
sends a pose per part (two small messages), never geometry.

By default the arm is drawn from primitives (cylinders and boxes) sized after UFACTORY's link geometry
(`shared/xarm6`); pass `meshes=` a folder holding UFACTORY's visual meshes to draw those instead. The project
does not ship the meshes: the user names the folder.

No torch here: the app must start fast on the rig PC.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import viser

from collect.geometry import matrix_to_quat_xyzw, quat_xyzw_to_matrix, transform
from collect.kinematics import DEFAULT_WORKSPACE, HOME_JOINTS, TCP_OFFSET, Workspace, link_poses, tcp_pose
from collect.sim.render import wrist_camera_pose
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN

_log = logging.getLogger(__name__)

TargetCallback = Callable[[np.ndarray, np.ndarray, int | None], None]
"""Receives the dragged target: position (3,) m and rotation (3, 3), both in the robot base frame, and the id
of the browser tab that dragged it (the app checks that tab holds control)."""

ARM_LINKS = ("link_base", "link1", "link2", "link3", "link4", "link5", "link6")
GRIPPER_LINKS = (
    "left_outer_knuckle",
    "left_finger",
    "left_inner_knuckle",
    "right_outer_knuckle",
    "right_finger",
    "right_inner_knuckle",
)

Rgb = tuple[int, int, int]
ARM_WHITE: Rgb = (238, 238, 234)
ARM_DARK: Rgb = (72, 74, 80)
GRIPPER_BODY: Rgb = (58, 60, 65)
FINGER_GREY: Rgb = (150, 153, 158)
PAD_RUBBER: Rgb = (34, 34, 36)
CAMERA_BLACK: Rgb = (44, 44, 48)
CHIP_ORANGE: Rgb = (255, 112, 18)
CHIP_CRUSHED: Rgb = (96, 84, 76)  # the sim's chip once squeezed too hard, as collect.sim.render has it
PLATE_WHITE: Rgb = (238, 240, 244)
TABLE_WOOD: Rgb = (196, 170, 132)
MAT_GREEN: Rgb = (44, 96, 76)
GRID_MINOR: Rgb = (74, 130, 104)
GRID_MAJOR: Rgb = (132, 182, 156)
GHOST_BLUE: Rgb = (80, 160, 255)
WORKSPACE_GREY: Rgb = (150, 150, 160)

# gripper linkage (shared/xarm6/xarm6.yaml, in the gripper base = link6 frame). The outer knuckle turns about
# its pivot's x axis and the finger turns back by the same angle, so the fingers stay parallel to the palm.
_OUTER_PIVOT = (0.035, 0.059098)  # (|y|, z) of the outer knuckle's pivot
_INNER_PIVOT = (0.02, 0.074098)  # (|y|, z) of the inner knuckle's pivot
_KNUCKLE_TO_FINGER = (0.035465, 0.042039)  # (|y|, z) of the finger joint in the outer knuckle's frame
_KNUCKLE_LEN = float(np.hypot(*_KNUCKLE_TO_FINGER))
_KNUCKLE_REST = float(np.arctan2(*_KNUCKLE_TO_FINGER))  # the knuckle's lean at drive angle 0
# finger joint to the pad's face, along y: the pads are `opening` apart (the same linkage as the sim renderer)
_PAD_INSET = 0.026
_PLATE_HEIGHT = 0.012  # m, the plate's thickness (as the sim renderer draws it)
_TABLE_X, _TABLE_Y, _TABLE_THICKNESS = (-0.45, 1.05), (-0.85, 0.85), 0.04
_MAT_X, _MAT_Y = (0.1, 0.78), (-0.52, 0.52)

# where UFACTORY's visual meshes sit in a mesh folder: this project's layout (shared/xarm6/meshes), xarm_ros's
# (xarm_description/meshes), or all files side by side; the first folder holding the file wins
_MESH_FILES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    *((name, f"{name}.stl", ("arm", "xarm6/visual", ".")) for name in ARM_LINKS),
    ("gripper_base", "base_link.stl", ("gripper", "gripper/xarm", ".")),
    *((name, f"{name}.stl", ("gripper", "gripper/xarm", ".")) for name in GRIPPER_LINKS),
)
_MESH_FRAME = {"gripper_base": "link6"}  # the gripper base is fixed to the flange at its origin


class MeshFolderError(FileNotFoundError):
    """The mesh folder the user named lacks a file the arm needs; the message names the folder and the file."""


# ----------------------------------------------------------------------------------------------------------
# geometry helpers


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    q = matrix_to_quat_xyzw(rotation)
    return np.array([q[3], q[0], q[1], q[2]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def gripper_drive_angle(gripper: float) -> float:
    """Knuckle angle (rad) of the xArm gripper at `gripper` (0 closed .. 850 open), about 0.05 open .. 0.87 closed.

    Taken from the pad opening (0.1 mm per unit) through the parallel linkage, so the pads stand exactly
    `gripper / 10` mm apart, as in the simulator."""
    opening_m = float(np.clip(gripper, 0.0, GRIPPER_OPEN)) * GRIPPER_MM_PER_UNIT * 1e-3
    finger_y = opening_m / 2.0 + _PAD_INSET
    lean = float(np.arcsin(np.clip((finger_y - _OUTER_PIVOT[0]) / _KNUCKLE_LEN, -1.0, 1.0)))
    return _KNUCKLE_REST - lean


def gripper_link_poses(flange: np.ndarray, gripper: float) -> dict[str, np.ndarray]:
    """World poses (4x4) of the gripper's knuckles and fingers for the flange pose (link6) and `gripper`.

    Keys are GRIPPER_LINKS. Each finger frame keeps the flange's orientation (the linkage is a parallelogram)
    and sits at the finger joint; UFACTORY's finger mesh has its pad face 26 mm inboard of it."""
    flange = np.asarray(flange, dtype=float)
    angle = gripper_drive_angle(gripper)
    poses: dict[str, np.ndarray] = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        turn = _rot_x(sign * angle)
        outer = flange @ transform(turn, (0.0, sign * _OUTER_PIVOT[0], _OUTER_PIVOT[1]))
        finger_offset = transform(turn.T, (0.0, sign * _KNUCKLE_TO_FINGER[0], _KNUCKLE_TO_FINGER[1]))
        poses[f"{side}_outer_knuckle"] = outer
        poses[f"{side}_finger"] = outer @ finger_offset
        poses[f"{side}_inner_knuckle"] = flange @ transform(
            turn, (0.0, sign * _INNER_PIVOT[0], _INNER_PIVOT[1])
        )
    return poses


def _z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking +z onto `direction` (unit), for cylinders drawn between two points."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


# ----------------------------------------------------------------------------------------------------------
# primitives


@dataclass(frozen=True)
class _Cylinder:
    frame: str
    start: tuple[float, float, float]  # axis end points in the frame, m
    end: tuple[float, float, float]
    radius: float
    color: Rgb


@dataclass(frozen=True)
class _Box:
    frame: str
    center: tuple[float, float, float]  # in the frame, m
    size: tuple[float, float, float]  # full edge lengths along the frame's axes (or `rotation`'s), m
    color: Rgb
    rotation: tuple[tuple[float, ...], ...] | None = None


def _wrist_camera_box() -> _Box:
    cam = wrist_camera_pose(TCP_OFFSET)  # the D455 in the link6 frame, OpenCV axes (x along the long side)
    # the body sits just behind the optical centre, as in the simulator, so the wrist view never sees it
    center = cam[:3, :3] @ np.array([0.0, 0.0, -0.015]) + cam[:3, 3]
    rotation = tuple(tuple(float(v) for v in row) for row in cam[:3, :3])
    position = (float(center[0]), float(center[1]), float(center[2]))
    return _Box("link6", position, (0.124, 0.029, 0.026), CAMERA_BLACK, rotation)


def _finger_boxes(side: str, sign: float) -> list[_Box]:
    frame = f"{side}_finger"
    # UFACTORY's finger spans y -26 .. +6 mm (pad side inboard), z -6 .. 61 mm in its frame; mirrored on the right
    return [
        _Box(frame, (0.0, sign * -0.0085, 0.0275), (0.032, 0.029, 0.067), FINGER_GREY),
        _Box(frame, (0.0, sign * -(_PAD_INSET - 0.0015), 0.043), (0.022, 0.003, 0.034), PAD_RUBBER),
    ]


def _arm_primitives() -> list[_Cylinder | _Box]:
    """The arm from primitives, in each link's frame. Sizes follow the bounds of UFACTORY's link meshes."""
    w, d = ARM_WHITE, ARM_DARK
    return [
        _Cylinder("link_base", (0, 0, 0), (0, 0, 0.13), 0.063, w),
        _Cylinder("link_base", (0, 0, 0.13), (0, 0, 0.155), 0.052, d),
        _Box("link_base", (-0.07, 0.0, 0.04), (0.045, 0.07, 0.07), w),  # cable connector at the back
        _Cylinder("link1", (0, 0, -0.112), (0, 0, -0.035), 0.047, w),  # column up to the shoulder
        _Cylinder("link1", (0, -0.06, 0), (0, 0.07, 0), 0.05, w),  # J2 housing, along J2's axis (link1 y)
        _Cylinder("link1", (0, 0.07, 0), (0, 0.085, 0), 0.036, d),
        _Cylinder("link2", (0, -0.045, 0), (0.0535, -0.24, 0), 0.042, w),  # upper arm
        _Cylinder("link3", (0, 0, -0.055), (0, 0, 0.06), 0.046, w),  # elbow (J3)
        _Cylinder("link3", (0, 0, 0.06), (0, 0, 0.074), 0.034, d),
        _Cylinder("link3", (0.0775, -0.02, 0), (0.0775, 0.165, 0), 0.042, w),  # forearm, along J4's axis
        _Cylinder("link4", (0, 0, -0.178), (0, 0, -0.166), 0.043, d),  # J4 ring
        _Cylinder("link4", (0, 0, -0.166), (0, 0, -0.04), 0.04, w),
        _Cylinder("link5", (0, 0, -0.045), (0, 0, 0.048), 0.042, w),  # J5 housing
        _Cylinder("link5", (0, 0, -0.06), (0, 0, -0.045), 0.032, d),
        _Cylinder("link5", (0.076, -0.035, 0), (0.076, 0.069, 0), 0.037, w),  # J6 housing, along link5 y
        _Cylinder("link6", (0, 0, -0.028), (0, 0, -0.004), 0.037, d),  # flange
        _Cylinder("link6", (0, 0, -0.004), (0, 0, 0.008), 0.041, GRIPPER_BODY),
        _Box("link6", (0.0, 0.0, 0.0555), (0.075, 0.102, 0.095), GRIPPER_BODY),  # the gripper's palm
        _wrist_camera_box(),
        *_finger_boxes("left", 1.0),
        *_finger_boxes("right", -1.0),
    ]


def _ghost_primitives() -> list[_Box]:
    """A see-through gripper at the target, in the TCP frame (the gizmo's), fingers open."""
    palm_z = 0.0555 - float(TCP_OFFSET[2, 3])
    finger = gripper_link_poses(np.eye(4), GRIPPER_OPEN)["left_finger"][:3, 3]
    y, z = float(finger[1]), float(finger[2]) - float(TCP_OFFSET[2, 3])
    return [
        _Box("ghost", (0.0, 0.0, palm_z), (0.075, 0.102, 0.095), GHOST_BLUE),
        _Box("ghost", (0.0, y - 0.0085, z + 0.0275), (0.032, 0.029, 0.067), GHOST_BLUE),
        _Box("ghost", (0.0, -y + 0.0085, z + 0.0275), (0.032, 0.029, 0.067), GHOST_BLUE),
    ]


# ----------------------------------------------------------------------------------------------------------
# meshes

_STL_FACET = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
_ASCII_VERTEX = re.compile(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)")


def load_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and faces (F, 3) uint32 of a binary or ASCII STL file; shared corners merged.

    Raises ValueError naming the file when it is not an STL or holds no triangles."""
    data = Path(path).read_bytes()
    count = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    if count >= 0 and len(data) == 84 + _STL_FACET.itemsize * count:
        corners = np.frombuffer(data, dtype=_STL_FACET, count=count, offset=84)["vertices"].reshape(-1, 3)
    elif data.lstrip()[:5].lower() == b"solid":
        try:
            corners = np.array(_ASCII_VERTEX.findall(data), dtype=np.float32).reshape(-1, 3)
        except ValueError as error:
            raise ValueError(f"{path}: unreadable vertex in the ASCII STL ({error})") from error
        if len(corners) % 3:
            raise ValueError(f"{path}: {len(corners)} vertices do not make whole triangles")
    else:
        raise ValueError(f"{path} is not an STL file (neither binary nor ASCII 'solid ...')")
    if len(corners) == 0:
        raise ValueError(f"{path} holds no triangles")
    if not np.all(np.isfinite(corners)):
        raise ValueError(f"{path} has non-finite vertex coordinates")
    vertices, inverse = np.unique(corners, axis=0, return_inverse=True)
    return vertices.astype(np.float32), inverse.reshape(-1, 3).astype(np.uint32)


def find_mesh_files(folder: Path) -> dict[str, Path]:
    """The STL file of each arm and gripper part in `folder` (keys: ARM_LINKS, "gripper_base", GRIPPER_LINKS).

    Accepts this project's layout (`arm/link1.stl`, `gripper/base_link.stl`, as in shared/xarm6/meshes),
    xarm_ros's (`xarm6/visual/`, `gripper/xarm/`) or all files in `folder` itself; `.STL` counts too.
    Raises MeshFolderError naming the folder and the first missing file."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise MeshFolderError(
            f"mesh folder {folder} does not exist (or is not a folder): name the folder holding UFACTORY's "
            "xArm6 visual meshes (arm/link_base.stl, arm/link1.stl .. , gripper/base_link.stl ..), "
            "or leave it unset to draw the arm from primitives"
        )
    found: dict[str, Path] = {}
    for part, file_name, subfolders in _MESH_FILES:
        path = _find_file(folder, subfolders, file_name)
        if path is None:
            expected = folder / subfolders[0] / file_name
            elsewhere = ", ".join(str(folder / s / file_name) for s in subfolders[1:])
            raise MeshFolderError(
                f"mesh folder {folder} lacks {expected} (also looked for {elsewhere}): the xArm6 needs all of "
                f"{', '.join(f for _, f, _ in _MESH_FILES)}; copy the missing file from UFACTORY's "
                "xarm_description package, or leave the mesh folder unset to draw the arm from primitives"
            )
        found[part] = path
    return found


def _find_file(folder: Path, subfolders: tuple[str, ...], file_name: str) -> Path | None:
    for sub in subfolders:
        directory = folder / sub
        if not directory.is_dir():
            continue
        exact = directory / file_name
        if exact.is_file():
            return exact
        for candidate in directory.iterdir():  # UFACTORY's packages spell some suffixes .STL
            if candidate.name.lower() == file_name.lower() and candidate.is_file():
                return candidate
    return None


# ----------------------------------------------------------------------------------------------------------
# the scene


class ArmScene:
    """The Record view's scene on a viser server: arm, gripper, table, chip, plate and the teleop target gizmo.

    `update` may run from any thread (the app's ~30 Hz refresh loop); gizmo drags arrive on viser's event loop.
    All nodes live under `root`, so hiding the view hides the lot (`visible`)."""

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        meshes: Path | None = None,
        workspace: Workspace = DEFAULT_WORKSPACE,
        root: str = "/record",
        gizmo_scale: float = 0.15,
    ) -> None:
        """Draws the scene at the home pose. `meshes` names a folder of UFACTORY's xArm6 visual meshes (STL);
        without it the arm is drawn from primitives. Raises MeshFolderError when a mesh is missing and
        ValueError when one is not a readable STL, before adding anything to the scene."""
        self._server = server
        self._workspace = workspace
        self._root_name = root.rstrip("/") or "/record"
        self._gizmo_scale = gizmo_scale
        mesh_files = find_mesh_files(meshes) if meshes is not None else None
        loaded = {part: load_stl(path) for part, path in mesh_files.items()} if mesh_files else None

        self._lock = threading.Lock()
        self._last: tuple[np.ndarray, float] | None = None
        self._target_callbacks: list[TargetCallback] = []

        scene = server.scene
        scene.set_up_direction("+z")  # the arm's base frame: z up (viser's default, stated for the reader)
        with server.atomic():
            self._root = scene.add_frame(self._root_name, show_axes=False)
            self._add_table()
            moving = ARM_LINKS + (GRIPPER_LINKS if loaded else ("left_finger", "right_finger"))
            self._frames = {
                name: scene.add_frame(self._name("arm", name), show_axes=False) for name in moving
            }
            if loaded is None:
                for index, primitive in enumerate(_arm_primitives()):
                    self._add_primitive(self._name("arm", primitive.frame, f"p{index}"), primitive)
            else:
                for part, (vertices, faces) in loaded.items():
                    frame = _MESH_FRAME.get(part, part)
                    color = ARM_WHITE if part in ARM_LINKS else GRIPPER_BODY
                    if part.endswith("finger"):
                        color = FINGER_GREY
                    scene.add_mesh_simple(
                        self._name("arm", frame, f"mesh_{part}"), vertices, faces, color=color
                    )
            self._add_objects()
            self._add_target()
        self.update(HOME_JOINTS, GRIPPER_OPEN)

    # ------------------------------------------------------------------ building

    def _name(self, *parts: str) -> str:
        return "/".join((self._root_name, *parts))

    def _add_primitive(self, name: str, part: _Cylinder | _Box, *, opacity: float | None = None) -> None:
        scene = self._server.scene
        if isinstance(part, _Cylinder):
            start, end = np.array(part.start, dtype=float), np.array(part.end, dtype=float)
            axis = end - start
            scene.add_cylinder(
                name,
                radius=part.radius,
                height=float(np.linalg.norm(axis)),
                color=part.color,
                position=(start + end) / 2.0,
                wxyz=_wxyz(_z_to(axis)),
                opacity=opacity,
            )
        else:
            rotation = np.eye(3) if part.rotation is None else np.array(part.rotation)
            scene.add_box(
                name,
                color=part.color,
                dimensions=part.size,
                position=part.center,
                wxyz=_wxyz(rotation),
                opacity=opacity,
            )

    def _add_table(self) -> None:
        scene = self._server.scene
        scene.add_box(
            self._name("table"),
            color=TABLE_WOOD,
            dimensions=(_TABLE_X[1] - _TABLE_X[0], _TABLE_Y[1] - _TABLE_Y[0], _TABLE_THICKNESS),
            position=(sum(_TABLE_X) / 2.0, sum(_TABLE_Y) / 2.0, -_TABLE_THICKNESS / 2.0),  # top at z = 0
        )
        # the cutting mat with its 2 cm grid, a hair above the table top so the two never z-fight
        scene.add_grid(
            self._name("mat"),
            width=_MAT_X[1] - _MAT_X[0],
            height=_MAT_Y[1] - _MAT_Y[0],
            plane="xy",
            cell_size=0.02,
            cell_color=GRID_MINOR,
            section_size=0.1,
            section_color=GRID_MAJOR,
            plane_color=MAT_GREEN,
            plane_opacity=1.0,
            position=(sum(_MAT_X) / 2.0, sum(_MAT_Y) / 2.0, 5e-4),
        )
        ws = self._workspace
        scene.add_box(
            self._name("workspace"),
            color=WORKSPACE_GREY,
            dimensions=(ws.x_max - ws.x_min, ws.y_max - ws.y_min, ws.z_max - ws.z_min),
            position=((ws.x_min + ws.x_max) / 2.0, (ws.y_min + ws.y_max) / 2.0, (ws.z_min + ws.z_max) / 2.0),
            wireframe=True,
            cast_shadow=False,
            receive_shadow=False,
        )

    def _add_objects(self) -> None:
        scene = self._server.scene
        # hidden until the first update_objects: the world's layout comes from the session, not from here
        self._chip = scene.add_box(
            self._name("chip"), color=CHIP_ORANGE, dimensions=(0.05, 0.035, 0.006), visible=False
        )
        self._plate = scene.add_cylinder(
            self._name("plate"), radius=0.09, height=_PLATE_HEIGHT, color=PLATE_WHITE, visible=False
        )
        self._objects: tuple[np.ndarray, tuple[float, float, float], np.ndarray, float, bool] | None = None

    def _add_target(self) -> None:
        home = tcp_pose(HOME_JOINTS)
        self._target = self._server.scene.add_transform_controls(
            self._name("target"),
            scale=self._gizmo_scale,
            position=home[:3, 3],
            wxyz=_wxyz(home[:3, :3]),
            depth_test=False,  # stays grabbable behind the arm
        )
        # the ghost hangs under the gizmo, so the browser moves it with the drag without a round trip
        for index, part in enumerate(_ghost_primitives()):
            self._add_primitive(self._name("target", f"ghost{index}"), part, opacity=0.3)
        self._target.on_update(self._on_gizmo)

    # ------------------------------------------------------------------ arm

    @property
    def frames(self) -> Mapping[str, viser.FrameHandle]:
        """The moving frames by part name (ARM_LINKS, then the gripper's), each posed in the base frame."""
        return MappingProxyType(self._frames)

    def update(self, joints: np.ndarray, gripper: float) -> bool:
        """Pose the arm at `joints` (6,) rad and the gripper at `gripper` (0 closed .. 850 open).

        Cheap enough for a 30 Hz loop on any thread: only node poses are sent, and nothing when neither input
        changed. Returns whether anything was sent. Raises ValueError for a wrong shape or non-finite input."""
        q = np.array(joints, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joints must be 6 finite angles in rad, got {joints!r}")
        g = float(gripper)
        if not np.isfinite(g):
            raise ValueError(f"gripper must be a finite position 0..850, got {gripper!r}")
        with self._lock:
            if self._last is not None and self._last[1] == g and np.array_equal(self._last[0], q):
                return False
            self._last = (q, g)
            chain = link_poses(q)
            poses = dict(zip(ARM_LINKS, chain, strict=True))
            poses.update(gripper_link_poses(chain[6], g))
            with self._server.atomic():  # the browser applies the whole pose at once: no torn arm
                for name, handle in self._frames.items():
                    pose = poses[name]
                    handle.position = pose[:3, 3]
                    handle.wxyz = _wxyz(pose[:3, :3])
        return True

    # ------------------------------------------------------------------ objects

    def update_objects(
        self,
        chip_pose: np.ndarray,
        chip_size: tuple[float, float, float],
        plate_position: np.ndarray,
        plate_radius: float,
        *,
        crushed: bool = False,
    ) -> None:
        """Show the chip (box of `chip_size` m at `chip_pose` 4x4, its centre; greyed when `crushed`) and the
        plate (disc of `plate_radius` m whose bottom centre is `plate_position` (3,)), both in the base frame,
        as in `collect.sim.state.WorldSnapshot`. Sends nothing when nothing changed."""
        pose = np.array(chip_pose, dtype=float)
        size = (float(chip_size[0]), float(chip_size[1]), float(chip_size[2]))
        plate = np.array(plate_position, dtype=float)
        radius = float(plate_radius)
        if pose.shape != (4, 4) or plate.shape != (3,) or not (radius > 0 and min(size) > 0):
            raise ValueError(
                "update_objects needs a 4x4 chip pose, a positive chip size, a (3,) plate position and a "
                f"positive plate radius; got shapes {pose.shape}, {size}, {plate.shape}, {radius}"
            )
        with self._lock:
            last = self._objects
            if (
                last is not None
                and np.array_equal(last[0], pose)
                and last[1] == size
                and np.array_equal(last[2], plate)
                and last[3] == radius
                and last[4] == crushed
            ):
                return
            self._objects = (pose, size, plate, radius, crushed)
            with self._server.atomic():
                self._chip.position = pose[:3, 3]
                self._chip.wxyz = _wxyz(pose[:3, :3])
                if tuple(self._chip.dimensions) != size:
                    self._chip.dimensions = size
                color = CHIP_CRUSHED if crushed else CHIP_ORANGE
                if tuple(self._chip.color) != color:
                    self._chip.color = color
                self._plate.position = plate + np.array([0.0, 0.0, _PLATE_HEIGHT / 2.0])
                if self._plate.radius != radius:
                    self._plate.radius = radius
                self._chip.visible = True
                self._plate.visible = True

    # ------------------------------------------------------------------ teleop target

    def on_target(self, callback: TargetCallback) -> TargetCallback:
        """Register `callback(position (3,), rotation (3, 3), client_id)`, called with the base-frame target
        each time the operator drags the gizmo (already clamped into the workspace). Usable as a decorator.

        It runs on viser's event loop, in drag order: keep it quick (store the target for the control loop)."""
        self._target_callbacks.append(callback)
        return callback

    def set_target(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Move the gizmo (and its ghost) to `position` (3,) m and `rotation` (3, 3) in the base frame, e.g. when
        the autopilot drives or on reset. Does not call the on_target callbacks. Returns the position shown:
        `position` clamped into the workspace."""
        p = np.array(position, dtype=float)
        r = np.array(rotation, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"target position must be 3 finite numbers in m, got {position!r}")
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) <= 0:
            raise ValueError("target rotation must be a 3x3 rotation matrix (orthonormal, determinant +1)")
        clamped = self._workspace.clamp(p)
        with self._server.atomic():
            self._target.position = clamped
            self._target.wxyz = _wxyz(r)
        return clamped

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """The gizmo's pose as the server holds it: position (3,) and rotation (3, 3), base frame."""
        wxyz = np.array(self._target.wxyz, dtype=float)
        return np.array(self._target.position, dtype=float), quat_xyzw_to_matrix(wxyz[[1, 2, 3, 0]])

    async def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        # async, so viser awaits it on its event loop: drag updates are handled in order, and the snap-back
        # below is queued before viser echoes the pose to the other browsers
        if event.phase != "update":
            return
        handle = event.target
        dragged = np.array(handle.position, dtype=float)
        wxyz = np.array(handle.wxyz, dtype=float)
        rotation = quat_xyzw_to_matrix(wxyz[[1, 2, 3, 0]])
        clamped = self._workspace.clamp(dragged)
        if not np.array_equal(clamped, dragged):
            handle.position = clamped  # snap the gizmo back to the workspace's edge, in every browser
        for callback in list(self._target_callbacks):
            try:
                callback(clamped.copy(), rotation.copy(), event.client_id)
            except Exception:  # one broken listener must not starve the others
                _log.exception("target callback %r failed", callback)

    # ------------------------------------------------------------------ lifecycle

    @property
    def visible(self) -> bool:
        """Whether the whole scene shows; assign False to hide it (e.g. when the app switches views)."""
        return self._root.visible

    @visible.setter
    def visible(self, visible: bool) -> None:
        self._root.visible = visible

    def remove(self) -> None:
        """Take every node of this scene off the server."""
        self._target_callbacks.clear()
        self._root.remove()
