"""A CPU-cheap renderer of the simulated tabletop for the simulated D455 colour cameras.

The scene is a few hundred flat-shaded convex faces (faceted cylinders and boxes) drawn back to front with cv2
polygon fills (a painter's algorithm over parts), lit by one fixed light plus a weak headlight. Everything that
does not move is drawn once for a fixed camera and cached; a moving camera redraws the table as a handful of
polygons plus one batch of grid lines. A 640x480 frame takes about a millisecond on one core (bench.sim_render).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from collect.kinematics import TCP_OFFSET
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN, WorldSnapshot

NEAR_M = 0.01  # near plane: geometry closer than this to the camera is clipped away
_SHIFT = 4  # sub-pixel bits handed to cv2, so that slow motion glides instead of jumping whole pixels
_SCALE = float(1 << _SHIFT)
_MAX_PX = 60000.0  # clamp for projected coordinates, far beyond the image, to keep cv2's integers sane
# the cached static layer is drawn this many times larger, then shrunk: antialiasing at no per-frame cost
_SUPERSAMPLE = 3

_LIGHT = np.array([0.45, 0.3, 1.0]) / np.linalg.norm([0.45, 0.3, 1.0])  # towards the light, world frame
_AMBIENT, _DIFFUSE, _HEADLIGHT = 0.34, 0.56, 0.16
_SHADOW_GAIN = 0.68  # how much light a shadowed table keeps

# RGB before shading; the lit side of a face shows about this colour
ARM_WHITE = (238.0, 238.0, 234.0)
ARM_DARK = (72.0, 74.0, 80.0)
GRIPPER_BODY = (58.0, 60.0, 65.0)
FINGER_DARK = (150.0, 153.0, 158.0)
PAD_RUBBER = (34.0, 34.0, 36.0)
CAMERA_BLACK = (44.0, 44.0, 48.0)
CHIP_COLOR = (255.0, 112.0, 18.0)
CHIP_CRUSHED_COLOR = (96.0, 84.0, 76.0)  # a crushed chip turns dull grey-brown: the failure shows on video
PLATE_COLOR = (238.0, 240.0, 244.0)
PLATE_WELL = (208.0, 216.0, 228.0)
TABLE_WOOD = (196.0, 170.0, 132.0)
MAT_GREEN = (44.0, 96.0, 76.0)
GRID_MINOR = (74.0, 130.0, 104.0)
GRID_MAJOR = (132.0, 182.0, 156.0)
WALL = (206.0, 209.0, 214.0)
FLOOR = (112.0, 112.0, 118.0)

# table, cutting mat and grid (world frame: arm base at the origin, table top at z = 0)
_TABLE_X, _TABLE_Y, _TABLE_THICKNESS = (-0.45, 1.05), (-0.85, 0.85), 0.04
_MAT_X, _MAT_Y = (0.1, 0.78), (-0.52, 0.52)
_GRID_STEP, _GRID_MAJOR_EVERY = 0.02, 5
_WALL_X = -0.9
_PLATE_HEIGHT = 0.012

# gripper linkage (xarm6.yaml, link6 frame): the outer knuckle turns about its pivot and keeps the finger upright
_KNUCKLE_PIVOT = (0.035, 0.059098)  # (y, z) of the outer knuckle's pivot
_KNUCKLE_LEN = float(np.hypot(0.035465, 0.042039))
_PAD_INSET = 0.026  # finger joint to the pad's face, along y

# the wrist D455 in the TCP frame: on the flange side, 75 mm off the tool axis, 115 mm up, looking along tool z,
# tilted a little towards the axis so that the object under the gripper sits near the image centre
_WRIST_OFFSET = (-0.075, 0.0, -0.115)
_WRIST_TILT_RAD = float(np.deg2rad(6.0))


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics of a colour stream, in pixels (OpenCV: x right, y down, z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def d455_color(cls, width: int = 640, height: int = 480) -> CameraModel:
        """D455 colour intrinsics at `width` x `height`.

        The native 1280x800 sensor sees 90 x 64 deg; like the real camera, other resolutions scale it to cover
        the image and crop the centre, so 640x480 gives fx = fy = 384 (80 x 64 deg), the D455's own 4:3 mode.
        """
        focal = 640.0 * max(width / 1280.0, height / 800.0)
        return cls(width, height, focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def horizontal_fov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.width / (2.0 * self.fx))))

    @property
    def vertical_fov_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.height / (2.0 * self.fy))))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of camera-frame points (..., 3); NaN for points at or behind z = 0."""
        p = np.asarray(points_cam, dtype=float)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)
        uv[z <= 0] = np.nan
        return uv


def look_at(eye: np.ndarray | tuple[float, ...], target: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """Camera-in-world pose (4x4, OpenCV axes) at `eye` looking at `target`, image up towards world +z."""
    eye_v, target_v = np.asarray(eye, dtype=float), np.asarray(target, dtype=float)
    z = target_v - eye_v
    if np.linalg.norm(z) < 1e-12:
        raise ValueError("look_at needs a target away from the eye")
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: any right vector will do
        x = np.array([0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = eye_v
    return pose


def front_camera_pose() -> np.ndarray:
    """Pose (4x4, camera-in-world) of the third-person camera: in front of the table, above, a little to the
    side, so the arm's links do not line up behind each other and the whole workspace is in view."""
    return look_at((1.05, -0.5, 0.72), (0.33, 0.0, 0.2))


def _wrist_offset() -> np.ndarray:
    c, s = np.cos(_WRIST_TILT_RAD), np.sin(_WRIST_TILT_RAD)
    # image down = tool x (the fingers sit at the bottom edge), forward = tool z tilted towards +x
    z_cam, y_cam = np.array([s, 0.0, c]), np.array([c, 0.0, -s])
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([np.cross(y_cam, z_cam), y_cam, z_cam])
    pose[:3, 3] = _WRIST_OFFSET
    return pose


_TCP_FROM_WRIST_CAM = _wrist_offset()


def wrist_camera_pose(tcp_pose: np.ndarray) -> np.ndarray:
    """Pose (4x4, camera-in-world) of the wrist camera for a TCP pose: on the gripper, behind and above the TCP,
    looking along the tool z axis; the fingertips show at the bottom edge of the image."""
    return np.asarray(tcp_pose, dtype=float) @ _TCP_FROM_WRIST_CAM


Rgb = tuple[float, float, float]
Vec3 = tuple[float, float, float]


class _Builder:
    """Collects convex parts (local points, faces, normals, colours) attached to numbered frames."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.point_frame: list[int] = []
        self.faces: list[list[int]] = []
        self.normals: list[np.ndarray] = []
        self.face_frame: list[int] = []
        self.face_color: list[Rgb] = []
        self.face_part: list[int] = []
        self.part_frame: list[int] = []
        self.part_anchor: list[np.ndarray] = []
        self._n = 0

    def part(
        self, frame: int, pts: np.ndarray, faces: list[list[int]], normals: np.ndarray, color: Rgb
    ) -> None:
        part_id = len(self.part_frame)
        self.points.append(pts)
        self.point_frame += [frame] * len(pts)
        for face, normal in zip(faces, normals, strict=True):
            self.faces.append([self._n + i for i in face])
            self.normals.append(normal)
            self.face_frame.append(frame)
            self.face_color.append(color)
            self.face_part.append(part_id)
        self.part_frame.append(frame)
        self.part_anchor.append(pts.mean(axis=0))
        self._n += len(pts)

    def cylinder(self, frame: int, a: Vec3, b: Vec3, radius: float, color: Rgb, *, sides: int = 16) -> None:
        a_v, b_v = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        axis = (b_v - a_v) / np.linalg.norm(b_v - a_v)
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(axis, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        phi = np.arange(sides) * (2.0 * np.pi / sides)
        ring = np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2)
        mid = phi + np.pi / sides
        side_normals = np.outer(np.cos(mid), e1) + np.outer(np.sin(mid), e2)
        pts = np.concatenate([a_v + radius * ring, b_v + radius * ring])
        faces = [[k, (k + 1) % sides, sides + (k + 1) % sides, sides + k] for k in range(sides)]
        faces += [list(range(sides)), list(range(sides, 2 * sides))]
        self.part(frame, pts, faces, np.vstack([side_normals, -axis, axis]), color)

    def box(self, frame: int, center: Vec3, half: Vec3, color: Rgb, *, rot: np.ndarray | None = None) -> None:
        rot = np.eye(3) if rot is None else rot
        # corner k has signs from its bits: x = bit 2, y = bit 1, z = bit 0
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        pts = np.asarray(center, dtype=float) + (signs * np.asarray(half, dtype=float)) @ rot.T
        faces, normals = [], []
        for axis in range(3):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            for sign in (-1, 1):
                face = []
                for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    corner = [0, 0, 0]
                    corner[axis], corner[u], corner[v] = sign, su, sv
                    face.append(sum(((c + 1) // 2) << (2 - i) for i, c in enumerate(corner)))
                faces.append(face)
                normals.append(rot[:, axis] * sign)
        self.part(frame, pts, faces, np.array(normals), color)

    def build(self) -> _Geometry:
        width = max(len(f) for f in self.faces)
        face_idx = np.array([f + [f[-1]] * (width - len(f)) for f in self.faces], dtype=np.intp)
        point_frame = np.array(self.point_frame, dtype=np.intp)
        cuts = [0, *(np.flatnonzero(np.diff(point_frame)) + 1).tolist(), len(point_frame)]
        return _Geometry(
            points=np.concatenate(self.points),
            point_frame=point_frame,
            face_idx=face_idx,
            face_normal=np.array(self.normals, dtype=float),
            face_frame=np.array(self.face_frame, dtype=np.intp),
            face_color=np.array(self.face_color, dtype=float),
            face_part=np.array(self.face_part, dtype=np.intp),
            part_frame=np.array(self.part_frame, dtype=np.intp),
            part_anchor=np.array(self.part_anchor, dtype=float),
            frame_runs=tuple(itertools.pairwise(cuts)),
        )


@dataclass(frozen=True)
class _Geometry:
    points: np.ndarray  # (P, 3) in each point's frame
    point_frame: np.ndarray  # (P,)
    face_idx: np.ndarray  # (F, V) point indices, short faces padded by repeating their last vertex
    face_normal: np.ndarray  # (F, 3) in the face's frame
    face_frame: np.ndarray
    face_color: np.ndarray  # (F, 3) RGB before shading
    face_part: np.ndarray
    part_frame: np.ndarray
    part_anchor: np.ndarray  # (Q, 3) centroid, sorted by its distance to the camera
    # point index ranges, one per frame (the builder adds parts frame by frame)
    frame_runs: tuple[tuple[int, int], ...]

    def posed(
        self, frames: np.ndarray, rigid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points, face normals and part anchors for frame transforms (N, 4, 4); `rigid` are the same
        frames without any scaling, for the normals and anchors (default: `frames`)."""
        scaled = frames[:, :3, :3]
        rigid = frames if rigid is None else rigid
        rot, trans = rigid[:, :3, :3], rigid[:, :3, 3]
        pts = np.einsum("pij,pj->pi", scaled[self.point_frame], self.points) + trans[self.point_frame]
        normals = np.einsum("fij,fj->fi", rot[self.face_frame], self.face_normal)
        anchors = np.einsum("qij,qj->qi", rot[self.part_frame], self.part_anchor) + trans[self.part_frame]
        return pts, normals, anchors


@dataclass(frozen=True)
class _View:
    """A camera pose plus intrinsics, in the form the drawing code wants."""

    rot: np.ndarray  # world -> camera rotation (3x3)
    trans: np.ndarray
    position: np.ndarray  # camera centre in the world
    forward: np.ndarray  # optical axis in the world
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def of(cls, camera: CameraModel, pose: np.ndarray, scale: int = 1) -> _View:
        rot, offset = (
            pose[:3, :3].T,
            (scale - 1) / 2.0,
        )  # offset: pixel centres of a `scale` times larger image
        fx, fy, cx, cy = (v * scale for v in (camera.fx, camera.fy, camera.cx, camera.cy))
        width, height = camera.width * scale, camera.height * scale
        return cls(
            rot, -rot @ pose[:3, 3], pose[:3, 3], pose[:3, 2], fx, fy, cx + offset, cy + offset, width, height
        )

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        return pts @ self.rot.T + self.trans

    def in_frustum(self, face_pc: np.ndarray) -> np.ndarray:
        """(F,) False for polygons (F, V, 3) wholly outside one side plane of the view frustum. The planes pass
        through the camera centre, so the test holds for vertices behind the camera too."""
        x, y, z = face_pc[..., 0], face_pc[..., 1], face_pc[..., 2]
        margin = 2.0  # pixels
        sides = (
            self.fx * x + (self.cx + margin) * z,
            (self.width - 1 + margin - self.cx) * z - self.fx * x,
            self.fy * y + (self.cy + margin) * z,
            (self.height - 1 + margin - self.cy) * z - self.fy * y,
        )
        return np.logical_and.reduce([(side >= 0).any(axis=1) for side in sides])

    def to_pixels(self, pc: np.ndarray) -> np.ndarray:
        """Fixed-point (cv2 `shift`) pixel coordinates; points behind the near plane land somewhere harmless."""
        z = np.maximum(pc[..., 2], NEAR_M)
        uv = np.stack([self.fx * pc[..., 0] / z + self.cx, self.fy * pc[..., 1] / z + self.cy], axis=-1)
        return np.rint(np.clip(uv, -_MAX_PX, _MAX_PX) * _SCALE).astype(np.int32)


def _clip_near(poly: np.ndarray) -> np.ndarray | None:
    """One convex camera-frame polygon (V, 3) clipped to the near plane (Sutherland-Hodgman for a single plane,
    vectorised); None when less than a triangle is left."""
    nxt = np.roll(poly, -1, axis=0)
    inside, inside_next = poly[:, 2] >= NEAR_M, nxt[:, 2] >= NEAR_M
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (NEAR_M - poly[:, 2]) / (nxt[:, 2] - poly[:, 2])
        crossing = poly + t[:, None] * (nxt - poly)
    keep = np.stack([inside, inside != inside_next], axis=1).ravel()
    out = np.stack([poly, crossing], axis=1).reshape(-1, 3)[keep]
    return out if len(out) >= 3 else None


def _draw_faces(
    img: np.ndarray,
    view: _View,
    geom: _Geometry,
    pts: np.ndarray,
    normals: np.ndarray,
    anchors: np.ndarray | None,
) -> None:
    """Fill the faces that face the camera; parts back to front when `anchors` are given, else in build order."""
    first = pts[geom.face_idx[:, 0]]
    facing = np.flatnonzero(np.einsum("fi,fi->f", normals, view.position - first) > 0.0)
    idx = geom.face_idx[facing]
    pc = view.to_cam(pts)
    pix = view.to_pixels(pc)
    face_pc = pc[idx]
    in_front = face_pc[..., 2] >= NEAR_M
    whole = in_front.all(axis=1)
    face_pix = pix[idx]
    draw = np.flatnonzero(in_front.any(axis=1) & view.in_frustum(face_pc))
    n = normals[facing[draw]]
    shade = (
        _AMBIENT
        + _DIFFUSE * np.clip(n @ _LIGHT, 0.0, None)
        + _HEADLIGHT * np.clip(-(n @ view.forward), 0.0, None)
    )
    colors = np.clip(geom.face_color[facing[draw]] * shade[:, None], 0, 255).astype(np.int32).tolist()
    order = range(len(draw))
    if anchors is not None:
        dist = np.linalg.norm(anchors - view.position, axis=1)
        rank = np.empty(len(dist), dtype=np.intp)
        rank[np.argsort(-dist, kind="stable")] = np.arange(len(dist))
        order = np.argsort(rank[geom.face_part[facing[draw]]], kind="stable").tolist()
    whole_l, draw_l = whole.tolist(), draw.tolist()
    for k in order:
        f = draw_l[k]
        if whole_l[f]:
            cv2.fillConvexPoly(img, face_pix[f], colors[k], cv2.LINE_8, _SHIFT)
            continue
        clipped = _clip_near(pc[idx[f]])  # the padding's repeated vertices are harmless here
        if clipped is not None:
            cv2.fillConvexPoly(img, view.to_pixels(clipped), colors[k], cv2.LINE_8, _SHIFT)


def _draw_grid(img: np.ndarray, view: _View, segments: np.ndarray, major: np.ndarray, *, aa: bool) -> None:
    """Draw world segments (S, 2, 3), clipped to the near plane, in one cv2 call per colour."""
    pc = view.to_cam(segments)
    z = pc[..., 2]
    if (z < NEAR_M).any():
        keep = (z >= NEAR_M).any(axis=1)
        pc, z, major = pc[keep], z[keep], major[keep]
        a, b = pc[:, 0], pc[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = a + np.clip((NEAR_M - z[:, 0]) / (z[:, 1] - z[:, 0]), 0.0, 1.0)[:, None] * (b - a)
        pc = np.stack([np.where(z[:, :1] < NEAR_M, hit, a), np.where(z[:, 1:] < NEAR_M, hit, b)], axis=1)
    pix = view.to_pixels(pc)
    line = cv2.LINE_AA if aa else cv2.LINE_8
    for which, color in ((~major, GRID_MINOR), (major, GRID_MAJOR)):
        if which.any():
            cv2.polylines(img, pix[which], False, color, 1, line, _SHIFT)


def _grid_segments() -> tuple[np.ndarray, np.ndarray]:
    """The cutting mat's grid lines as world segments (S, 2, 3) just above the mat, and which ones are major."""
    segments, major = [], []
    z = 0.0012
    for i, x in enumerate(np.arange(_MAT_X[0], _MAT_X[1] + 1e-9, _GRID_STEP)):
        segments.append([[x, _MAT_Y[0], z], [x, _MAT_Y[1], z]])
        major.append(i % _GRID_MAJOR_EVERY == 0)
    for i, y in enumerate(np.arange(_MAT_Y[0], _MAT_Y[1] + 1e-9, _GRID_STEP)):
        segments.append([[_MAT_X[0], y, z], [_MAT_X[1], y, z]])
        major.append(i % _GRID_MAJOR_EVERY == 0)
    return np.array(segments), np.array(major)


def _rect(x: tuple[float, float], y: tuple[float, float], z: float) -> np.ndarray:
    return np.array([[x[0], y[0], z], [x[1], y[0], z], [x[1], y[1], z], [x[0], y[1], z]])


def _static_geometry(plate_position: np.ndarray, plate_radius: float) -> tuple[_Geometry, _Geometry]:
    """What never moves during an episode: (under the grid lines, over them), in world coordinates."""
    up = np.array([[0.0, 0.0, 1.0]])
    under = _Builder()
    wall = np.array([[_WALL_X, -6.0, -0.8], [_WALL_X, 6.0, -0.8], [_WALL_X, 6.0, 2.5], [_WALL_X, -6.0, 2.5]])
    under.part(0, wall, [[0, 1, 2, 3]], np.array([[1.0, 0.0, 0.0]]), WALL)
    # the table's edges, then its top as four strips around the mat: no pixel is filled twice
    (x0, x1), (y0, y1), bottom = _TABLE_X, _TABLE_Y, -_TABLE_THICKNESS
    edges = [((x1, y0), (x1, y1), (1, 0, 0)), ((x0, y1), (x0, y0), (-1, 0, 0))]
    edges += [((x0, y0), (x1, y0), (0, -1, 0)), ((x1, y1), (x0, y1), (0, 1, 0))]
    for a, b, normal in edges:
        edge = np.array([[a[0], a[1], bottom], [b[0], b[1], bottom], [b[0], b[1], 0.0], [a[0], a[1], 0.0]])
        under.part(0, edge, [[0, 1, 2, 3]], np.array([normal], dtype=float), TABLE_WOOD)
    strips = [((x0, _MAT_X[0]), (y0, y1)), ((_MAT_X[1], x1), (y0, y1))]
    strips += [(_MAT_X, (y0, _MAT_Y[0])), (_MAT_X, (_MAT_Y[1], y1))]
    for xs, ys in strips:
        under.part(0, _rect(xs, ys, 0.0), [[0, 1, 2, 3]], up, TABLE_WOOD)
    under.part(0, _rect(_MAT_X, _MAT_Y, 0.0), [[0, 1, 2, 3]], up, MAT_GREEN)
    over = _Builder()
    px, py = float(plate_position[0]), float(plate_position[1])
    over.cylinder(0, (px, py, 0.0), (px, py, _PLATE_HEIGHT), plate_radius, PLATE_COLOR, sides=28)
    phi = np.arange(28) * (2.0 * np.pi / 28)
    ring = 0.72 * plate_radius * np.column_stack([np.cos(phi), np.sin(phi), np.zeros(28)])
    well = ring + np.array([px, py, _PLATE_HEIGHT + 3e-4])  # the plate's inner disc, a shade darker
    over.part(0, well, [list(range(28))], up, PLATE_WELL)
    return under.build(), over.build()


def _dynamic_geometry(chip_color: Rgb = CHIP_COLOR) -> _Geometry:
    """The arm, gripper, wrist camera and chip. Frames: 0 base, 1-6 links, 7/8 left/right finger (at the finger
    joint), 9 the chip (scaled to its size). The knuckles stay inside the palm's box: not drawn."""
    g = _Builder()
    w, d = ARM_WHITE, ARM_DARK
    g.cylinder(0, (0, 0, 0), (0, 0, 0.13), 0.063, w)
    g.cylinder(0, (0, 0, 0.13), (0, 0, 0.155), 0.052, d, sides=12)
    g.cylinder(1, (0, 0, -0.112), (0, 0, -0.035), 0.047, w)  # column up to the shoulder
    g.cylinder(1, (0, -0.06, 0), (0, 0.07, 0), 0.05, w)  # J2 housing, along J2's axis (link1 y)
    g.cylinder(1, (0, 0.07, 0), (0, 0.085, 0), 0.036, d, sides=12)
    g.cylinder(2, (0, -0.045, 0), (0.0535, -0.24, 0), 0.042, w)  # upper arm
    g.cylinder(3, (0, 0, -0.055), (0, 0, 0.06), 0.046, w)  # elbow (J3)
    g.cylinder(3, (0, 0, 0.06), (0, 0, 0.074), 0.034, d, sides=12)
    g.cylinder(3, (0.0775, -0.02, 0), (0.0775, 0.165, 0), 0.042, w)  # forearm, along J4's axis
    g.cylinder(4, (0, 0, -0.178), (0, 0, -0.166), 0.043, d, sides=12)  # J4 ring
    g.cylinder(4, (0, 0, -0.166), (0, 0, -0.04), 0.04, w)
    g.cylinder(5, (0, 0, -0.045), (0, 0, 0.048), 0.042, w)  # J5 housing
    g.cylinder(5, (0, 0, -0.06), (0, 0, -0.045), 0.032, d, sides=12)
    g.cylinder(5, (0.076, -0.035, 0), (0.076, 0.069, 0), 0.037, w)  # J6 housing, along link5 y
    g.cylinder(6, (0, 0, -0.028), (0, 0, -0.004), 0.037, d)  # flange
    g.cylinder(6, (0, 0, -0.004), (0, 0, 0.008), 0.041, GRIPPER_BODY)
    g.box(6, (-0.0015, 0, 0.0555), (0.0265, 0.051, 0.0475), GRIPPER_BODY)
    cam = TCP_OFFSET @ _TCP_FROM_WRIST_CAM
    # the D455 body sits just behind its own optical centre, so the wrist view never sees it
    g.box(
        6,
        tuple(cam[:3, :3] @ [0, 0, -0.015] + cam[:3, 3]),
        (0.062, 0.0145, 0.013),
        CAMERA_BLACK,
        rot=cam[:3, :3],
    )
    for frame, side in ((7, 1.0), (8, -1.0)):
        g.box(frame, (0, -side * 0.017, 0.022), (0.011, 0.009, 0.039), FINGER_DARK)
        g.box(frame, (0, -side * (_PAD_INSET + 0.0015), 0.04), (0.0105, 0.0015, 0.019), PAD_RUBBER)
    g.box(9, (0, 0, 0), (0.5, 0.5, 0.5), chip_color)
    return g.build()


def _translation(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def _scene_frames(snapshot: WorldSnapshot) -> tuple[np.ndarray, np.ndarray]:
    """Point transforms (N, 4, 4) for _dynamic_geometry, and the same without the chip's scaling (normals)."""
    flange = np.asarray(snapshot.link_poses[6], dtype=float)
    opening_m = float(np.clip(snapshot.gripper_position, 0.0, GRIPPER_OPEN)) * GRIPPER_MM_PER_UNIT * 1e-3
    # parallel linkage: the finger joint rides on a circle around the knuckle pivot, the pads stay parallel
    y_joint = opening_m / 2.0 + _PAD_INSET
    phi = float(np.arcsin(np.clip((y_joint - _KNUCKLE_PIVOT[0]) / _KNUCKLE_LEN, -1.0, 1.0)))
    z_joint = _KNUCKLE_PIVOT[1] + _KNUCKLE_LEN * np.cos(phi)
    frames = [np.asarray(p, dtype=float) for p in snapshot.link_poses]
    frames += [flange @ _translation(0, y_joint, z_joint), flange @ _translation(0, -y_joint, z_joint)]
    chip = np.asarray(snapshot.chip_pose, dtype=float)
    frames.append(chip)
    rigid = np.stack(frames)
    scaled = rigid.copy()
    scaled[-1, :3, :3] = chip[:3, :3] * np.asarray(snapshot.chip_size, dtype=float)
    return scaled, rigid


@dataclass(frozen=True)
class _StaticScene:
    """The table for one plate placement, posed once (its frame is the world)."""

    under: tuple[_Geometry, np.ndarray, np.ndarray]  # geometry, world points, normals: drawn before the grid
    over: tuple[_Geometry, np.ndarray, np.ndarray]
    grid: np.ndarray
    grid_major: np.ndarray

    @classmethod
    def build(cls, plate_position: np.ndarray, plate_radius: float) -> _StaticScene:
        under, over = _static_geometry(plate_position, plate_radius)
        identity = np.eye(4)[None]
        grid, major = _grid_segments()
        return cls((under, *under.posed(identity)[:2]), (over, *over.posed(identity)[:2]), grid, major)

    def draw(self, img: np.ndarray, view: _View, *, aa: bool) -> None:
        _draw_faces(img, view, *self.under, None)
        _draw_grid(img, view, self.grid, self.grid_major, aa=aa)
        _draw_faces(img, view, *self.over, None)


class SceneRenderer:
    """Draws WorldSnapshots as one camera sees them, as RGB uint8 images.

    With `static_camera=True` the table is drawn once per camera pose, supersampled (antialiased), and reused
    while the pose stays the same: for the fixed front camera. A moving camera (the wrist) keeps the default,
    which redraws the table cheaply every frame. Either way the image depends only on the snapshot and pose.
    One renderer per camera thread: it keeps that cache.
    """

    def __init__(self, camera: CameraModel, *, static_camera: bool = False, shadows: bool = True) -> None:
        self.camera = camera
        self.static_camera = static_camera
        self.shadows = shadows
        self._dynamic = _dynamic_geometry()
        self._dynamic_crushed = _dynamic_geometry(CHIP_CRUSHED_COLOR)  # the same faces, the chip darkened
        self._floor = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
        self._floor[:] = np.array(FLOOR, dtype=np.uint8)
        self._scene_key: bytes | None = None
        self._scene: _StaticScene | None = None
        self._layer_key: bytes | None = None
        self._layer: np.ndarray | None = None

    def render(self, snapshot: WorldSnapshot, camera_pose: np.ndarray) -> np.ndarray:
        """The image (H, W, 3) uint8 RGB that a camera at `camera_pose` (4x4, camera-in-world, OpenCV axes)
        sees of `snapshot`."""
        pose = np.asarray(camera_pose, dtype=float)
        plate = np.asarray(snapshot.plate_position, dtype=float)
        scene_key = plate.tobytes() + np.float64(snapshot.plate_radius).tobytes()
        if scene_key != self._scene_key or self._scene is None:
            self._scene, self._scene_key = _StaticScene.build(plate, float(snapshot.plate_radius)), scene_key
        view = _View.of(self.camera, pose)
        if self.static_camera:
            img = self._cached_layer(self._scene, pose, pose.tobytes() + scene_key)
        else:
            img = self._floor.copy()
            self._scene.draw(img, view, aa=False)
        scaled, rigid = _scene_frames(snapshot)
        dynamic = self._dynamic_crushed if snapshot.chip_crushed else self._dynamic
        pts, normals, anchors = dynamic.posed(scaled, rigid)
        if self.shadows:
            self._draw_shadows(img, view, pts)
        _draw_faces(img, view, dynamic, pts, normals, anchors)
        return img

    def _cached_layer(self, scene: _StaticScene, pose: np.ndarray, key: bytes) -> np.ndarray:
        if key != self._layer_key or self._layer is None:
            big_view = _View.of(self.camera, pose, _SUPERSAMPLE)
            big = np.empty((big_view.height, big_view.width, 3), dtype=np.uint8)
            big[:] = np.array(FLOOR, dtype=np.uint8)
            scene.draw(big, big_view, aa=True)
            self._layer = cv2.resize(
                big, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA
            )
            self._layer_key = key
        return self._layer.copy()

    def _draw_shadows(self, img: np.ndarray, view: _View, pts: np.ndarray) -> None:
        """Darken the table where the arm blocks the light: each frame's points pushed along the light onto
        z = 0, their convex hull filled into a mask, the pixels under the mask dimmed."""
        height = np.clip(pts[:, 2], 0.0, None)
        pc = view.to_cam(pts - (height / _LIGHT[2])[:, None] * _LIGHT)
        pix = view.to_pixels(pc)
        hulls = [
            cv2.convexHull(pix[a:b]) for a, b in self._dynamic.frame_runs if (pc[a:b, 2] >= NEAR_M).all()
        ]
        if not hulls:
            return
        corners = np.concatenate(hulls).reshape(-1, 2) // (1 << _SHIFT)
        x0, y0 = np.clip(corners.min(axis=0), 0, [view.width, view.height]).tolist()
        x1, y1 = np.clip(corners.max(axis=0) + 2, 0, [view.width, view.height]).tolist()
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        offset = np.array([x0, y0], dtype=np.int32) << _SHIFT
        for hull in hulls:
            cv2.fillConvexPoly(mask, hull - offset, 1, cv2.LINE_8, _SHIFT)
        roi = img[y0:y1, x0:x1]  # a view: cv2 writes the dimmed pixels straight into the frame
        cv2.copyTo(cv2.convertScaleAbs(roi, alpha=_SHADOW_GAIN), mask, roi)
