"""Device interfaces of the rig: the samples devices produce and the Protocols drivers implement.

Every sample carries a `Stamp`: the device's capture time mapped onto the host clock, the host receive time
(both integer nanoseconds on `collect.clock.now_ns()`'s clock) and the device's own frame counter, so drops
(counter gaps) and latency (receive minus capture) stay visible all the way into the dataset.

Drivers block in `read()` until their next sample is available (a camera's next frame, a polled device's next
deadline) and raise `DeviceError` with a message an operator can act on. Generic loops never branch on which
driver they hold.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

Role = Literal["front", "wrist", "tactile", "arm", "gripper", "teleop"]
ROLES: tuple[Role, ...] = ("front", "wrist", "tactile", "arm", "gripper", "teleop")


class DeviceError(RuntimeError):
    """A device failed to open or read. The message names the device and what to check."""


@dataclass(frozen=True, slots=True)
class Stamp:
    capture_ns: int  # device capture time mapped onto the host clock
    receive_ns: int  # host time at which the driver received the sample
    seq: int  # device frame counter; a gap of k means k - 1 samples were dropped upstream


@dataclass(frozen=True, slots=True)
class StreamInfo:
    """What a device will produce, known before it connects."""

    name: str  # stream name in the episode file, e.g. "front", "tactile", "arm"
    kind: Literal["image", "tactile", "arm", "gripper", "teleop"]  # tactile: an image whose flow must survive
    rate_hz: float  # nominal rate; the recorder measures the achieved one
    width: int = 0  # images only
    height: int = 0
    has_depth: bool = False


@dataclass(frozen=True, slots=True)
class Frame:
    """One image from a colour camera or the tactile sensor."""

    stamp: Stamp
    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth: np.ndarray | None = None  # (H, W) uint16 depth in millimetres, aligned to `rgb`, if enabled


@dataclass(frozen=True, slots=True)
class ArmState:
    """One sample of the arm's state stream (~100 Hz)."""

    stamp: Stamp
    joints: np.ndarray  # (6,) rad
    joint_velocities: np.ndarray  # (6,) rad/s
    tcp_position: np.ndarray  # (3,) m, in the base frame
    tcp_rotation: np.ndarray  # (3, 3) rotation matrix of the TCP frame in the base frame
    mode: int = 0  # controller mode (xArm: 0 position, 1 servo, 2 free drive, ...)
    state: int = 0  # controller state (xArm: 0/1/2 ready or moving, 3 paused, 4 stopped)
    error_code: int = 0  # controller error, 0 when none
    link_poses: tuple[np.ndarray, ...] | None = (
        None  # 4x4 base-frame poses of link_base..link6, if the driver has them
    )


@dataclass(frozen=True, slots=True)
class GripperState:
    stamp: Stamp
    position: float  # xArm gripper units, 0 = closed, 850 = open
    target: float  # last commanded position, same units


@dataclass(frozen=True, slots=True)
class TeleopCommand:
    """What the operator (or a script) asks the arm to do at one control tick."""

    stamp: Stamp
    tcp_position: np.ndarray  # (3,) m, target in the base frame
    tcp_rotation: np.ndarray  # (3, 3) target orientation
    gripper: float  # target gripper position, 0 = closed, 850 = open
    joints: np.ndarray | None = None  # (6,) rad: a joint-space target, when the input produces one
    sent_joints: np.ndarray | None = (
        None  # (6,) rad: the joint target the arm driver actually sent (the action)
    )
    source: str = ""  # which input produced it ("scripted", "web", "spacemouse", ...)
    meta: dict[str, str] = field(default_factory=dict)  # e.g. the scripted phase


Sample = Frame | ArmState | GripperState | TeleopCommand


@dataclass(frozen=True, slots=True)
class CameraExtrinsics:
    """Where a camera sits: the pose of its optical frame (x right, y down, z forward) in `parent_frame`."""

    parent_frame: str  # a frame of the episode's /tf tree: "world", "link_base" (fixed camera), "tcp" (wrist)
    translation: tuple[float, float, float]  # m, the optical centre in the parent frame
    rotation_xyzw: tuple[float, float, float, float]  # unit quaternion of the optical frame in the parent

    @classmethod
    def from_matrix(cls, parent_frame: str, pose: np.ndarray) -> CameraExtrinsics:
        """From a 4x4 camera-in-parent transform."""
        from collect.geometry import matrix_to_quat_xyzw

        t = np.asarray(pose, dtype=float)
        x, y, z = (float(v) for v in t[:3, 3])
        qx, qy, qz, qw = (float(v) for v in matrix_to_quat_xyzw(t[:3, :3]))
        return cls(parent_frame, (x, y, z), (qx, qy, qz, qw))

    def matrix(self) -> np.ndarray:
        """The 4x4 camera-in-parent transform."""
        from collect.geometry import quat_xyzw_to_matrix, transform

        return transform(quat_xyzw_to_matrix(np.asarray(self.rotation_xyzw)), self.translation)


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """Intrinsics of a colour stream (as the SDK reports them) and, when measured, its pose on the rig.

    The fields follow `foxglove.CameraCalibration` / ROS CameraInfo, which the recorder writes once per episode
    on `/<stream>/calibration` (and the pose, if known, as a transform on `/<stream>/extrinsics`).
    """

    width: int  # pixels, of the image the calibration belongs to
    height: int
    K: tuple[float, ...]  # 3x3 row-major camera matrix: fx 0 cx / 0 fy cy / 0 0 1
    D: tuple[float, ...]  # distortion coefficients, in the order `distortion_model` defines
    distortion_model: str  # "plumb_bob" (k1 k2 p1 p2 k3), "rational_polynomial" or "kannala_brandt"
    frame_id: str  # the optical frame's name, the image stream's name (e.g. "front")
    extrinsics: CameraExtrinsics | None = None  # None: the camera's pose on the rig is not calibrated
    vendor_model: str = ""  # the SDK's own name for the model, e.g. RealSense "inverse_brown_conrady"

    @classmethod
    def pinhole(
        cls,
        *,
        width: int,
        height: int,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        frame_id: str,
        D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0),
        distortion_model: str = "plumb_bob",
        extrinsics: CameraExtrinsics | None = None,
        vendor_model: str = "",
    ) -> CameraCalibration:
        K = (float(fx), 0.0, float(cx), 0.0, float(fy), float(cy), 0.0, 0.0, 1.0)
        return cls(
            width, height, K, tuple(float(d) for d in D), distortion_model, frame_id, extrinsics, vendor_model
        )

    @property
    def fx(self) -> float:
        return self.K[0]

    @property
    def fy(self) -> float:
        return self.K[4]

    @property
    def cx(self) -> float:
        return self.K[2]

    @property
    def cy(self) -> float:
        return self.K[5]


@runtime_checkable
class Device(Protocol):
    """Lifecycle shared by every driver; use it through `with` (see `collect.rig.Rig`)."""

    name: str

    def streams(self) -> list[StreamInfo]:
        """The streams this device will produce, available before `open()`."""
        ...

    def open(self) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Calibrated(Protocol):
    """Cameras that know their intrinsics (after `open()`; None before, or when the SDK has none)."""

    def calibration(self) -> CameraCalibration | None: ...


@runtime_checkable
class ColorCamera(Device, Protocol):
    def read(self, timeout_s: float = 1.0) -> Frame:
        """Block until the next frame; raise `DeviceError` after `timeout_s` without one."""
        ...


@runtime_checkable
class TactileSensor(Device, Protocol):
    def read(self, timeout_s: float = 1.0) -> Frame:
        """Block until the next tactile image (preprocessed: cropped, 320x240 RGB)."""
        ...


@runtime_checkable
class Arm(Device, Protocol):
    def read(self, timeout_s: float = 1.0) -> ArmState:
        """Block until the next state sample of the report stream."""
        ...

    def command_pose(self, tcp_position: np.ndarray, tcp_rotation: np.ndarray) -> np.ndarray | None:
        """Stream a Cartesian target; the driver enforces limits and the per-step clamp.

        Returns the joint target (6,) actually sent to the arm, or None when the command was rejected."""
        ...

    def command_joints(self, joints: np.ndarray) -> np.ndarray | None:
        """Stream a joint-space target (rad); limits and the per-step clamp are enforced. Returns what was sent."""
        ...

    def stop(self) -> None:
        """Stop motion now (emergency stop); safe to call from any thread, at any time."""
        ...

    def resume(self) -> None:
        """Accept motion commands again after `stop` (the operator cleared the emergency stop)."""
        ...


@runtime_checkable
class Gripper(Device, Protocol):
    def read(self, timeout_s: float = 1.0) -> GripperState:
        """Block until the next polled position."""
        ...

    def command(self, position: float) -> None:
        """Set the target opening, 0 (closed) .. 850 (open)."""
        ...


@runtime_checkable
class TeleopInput(Device, Protocol):
    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        """The target for this control tick given the measured state; None holds the current target."""
        ...


@runtime_checkable
class Noted(Protocol):
    """Devices with something the operator should know while they stream (a setting the driver refused, a rate
    far from nominal, a reconnection): plain sentences that say what to do; empty when all is well."""

    def notes(self) -> list[str]: ...


def device_notes(devices: dict[Role, Device]) -> dict[str, list[str]]:
    """Every device's current notes, by role (roles without notes are left out)."""
    out: dict[str, list[str]] = {}
    for role, device in devices.items():
        if isinstance(device, Noted):
            notes = device.notes()
            if notes:
                out[role] = notes
    return out
