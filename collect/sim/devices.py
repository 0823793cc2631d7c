"""Simulated devices: the same Protocols as the real drivers, reading the shared `SimWorld`.

Each sensor behaves like the hardware it stands for where synchronisation code can tell: frames are captured on
the device's own schedule (with jitter), carry a device clock with its own offset and drift that the driver maps
onto the host clock, arrive after a transport latency, and are occasionally dropped (a counter gap).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from collect.clock import ClockMapper, Ticker, now_ns, sleep_until_ns
from collect.devices import (
    ArmState,
    CameraCalibration,
    CameraExtrinsics,
    DeviceError,
    Frame,
    GripperState,
    Role,
    Stamp,
    StreamInfo,
)
from collect.kinematics import IKError, clamp_tcp_step, limit_joint_step

if TYPE_CHECKING:
    from collect.config import SimArmConfig, SimCameraConfig, SimGripperConfig, SimTactileConfig
    from collect.sim.state import WorldSnapshot
    from collect.sim.world import SimWorld

_DRIFT_PPM = 20.0  # device crystal drift relative to the host
_NOISE_TILES, _NOISE_PAD = 4, 16


class _SensorNoise:
    """Cheap per-frame sensor noise: random windows into a few precomputed int8 tiles (~0.5 ms a frame).

    Real cameras never deliver two identical frames; without this a still scene would compress to nothing and
    understate episode sizes, and frame-differencing code would see an unrealistically clean signal.
    """

    def __init__(self, height: int, width: int, *, sigma: float, rng: np.random.Generator) -> None:
        shape = (_NOISE_TILES, height + _NOISE_PAD, width + _NOISE_PAD, 3)
        self._tiles = np.clip(np.round(rng.normal(0.0, sigma, shape)), -127, 127).astype(np.int8)
        self._rng = rng
        self._h, self._w = height, width

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        tile, dy, dx = self._rng.integers((0, 0, 0), (_NOISE_TILES, _NOISE_PAD + 1, _NOISE_PAD + 1))
        window = self._tiles[tile, dy : dy + self._h, dx : dx + self._w]
        return np.asarray(cv2.addWeighted(rgb, 1.0, window, 1.0, 0.0, dtype=cv2.CV_8U))


class _SensorClock:
    """Capture schedule, device clock and transport of one simulated sensor."""

    def __init__(
        self,
        *,
        rate_hz: float,
        latency_ms: float,
        jitter_ms: float,
        drop_probability: float,
        clock_offset_ms: float,
        rng: np.random.Generator,
    ) -> None:
        self._ticker = Ticker(rate_hz)
        self._rng = rng
        self._latency_ns = latency_ms * 1e6
        self._jitter_ns = jitter_ms * 1e6
        self._drop = drop_probability
        self._offset_ns = clock_offset_ms * 1e6
        self._t0 = now_ns()
        self._seq = 0
        self.frames = 0  # frames delivered
        self.injected = 0  # frames dropped on purpose (drop_probability), as a real sensor occasionally does
        self.late = 0  # frames never made because this host was too busy to render them in time
        # the driver knows the nominal transport latency (as RealSense's global-time mapping does), so the
        # mapped capture time is biased only by how much faster than nominal the fastest frame travelled
        self._mapper = ClockMapper(min_latency_ns=int(self._latency_ns))
        self.stop = threading.Event()

    def wait_capture(self) -> tuple[int, int]:
        """Sleep until the next frame that the device does not drop; returns (true capture ns, seq)."""
        while True:
            capture = self._ticker.next_deadline_ns() + int(self._rng.normal(0.0, self._jitter_ns))
            self._seq += 1 + self._ticker.missed
            if self.frames:  # deadlines before the first read passed while the rig was still opening
                self.late += self._ticker.missed
            self._ticker.missed = 0
            if self._rng.random() >= self._drop:
                break
            self.injected += 1
        self.frames += 1
        if not sleep_until_ns(capture, self.stop):
            raise DeviceError("device closed while waiting for a frame")
        return capture, self._seq

    def deliver(self, capture_true_ns: int, seq: int) -> Stamp:
        """Sleep until the frame arrives at the host and stamp it as a driver would."""
        extra = self._rng.gamma(2.0, 0.1 * self._latency_ns) if self._latency_ns > 0 else 0.0
        arrival = capture_true_ns + int(self._latency_ns + extra)
        sleep_until_ns(arrival, self.stop)
        receive = max(now_ns(), arrival)
        elapsed_s = (capture_true_ns - self._t0) / 1e9
        device_ns = capture_true_ns + int(self._offset_ns + _DRIFT_PPM * 1e-6 * elapsed_s * 1e9)
        return Stamp(capture_ns=self._mapper.to_host(device_ns, receive), receive_ns=receive, seq=seq)


class _SimDevice:
    """Opening acquires the shared world (starting its physics thread); closing releases it.

    `unplugged` is the fault-injection hook of the tests: while it is set the device fails as a disconnected
    one does (every read and command raises `DeviceError` naming it), and clearing it plugs it back in.
    """

    def __init__(self, role: Role, world: SimWorld) -> None:
        self.name = f"sim-{role}"
        self.role = role
        self.world = world
        self._open = False
        self.unplugged = threading.Event()

    def open(self) -> None:
        if not self._open:
            self.world.acquire()
            self._open = True

    def close(self) -> None:
        if self._open:
            self._open = False
            self.world.release()

    def _check_open(self) -> None:
        if not self._open:
            raise DeviceError(f"{self.name} is not open; open the rig before reading it")
        self._check_plugged()

    def _check_plugged(self) -> None:
        if self.unplugged.is_set():
            raise DeviceError(f"{self.name} disconnected (simulated unplug): check its cable and power")


class _SimSensor(_SimDevice):
    """A simulated sensor delivering frames on its own schedule and clock (see `_SensorClock`)."""

    kind: Literal["image", "tactile"] = "image"

    def __init__(
        self, role: Role, config: SimCameraConfig | SimTactileConfig, world: SimWorld, *, seed: int
    ) -> None:
        super().__init__(role, world)
        self.config = config
        self._seed = seed
        self._clock: _SensorClock | None = None

    def streams(self) -> list[StreamInfo]:
        c = self.config
        return [StreamInfo(self.role, self.kind, c.rate_hz, width=c.width, height=c.height)]

    def open(self) -> None:
        super().open()
        c = self.config
        self._clock = _SensorClock(
            rate_hz=c.rate_hz,
            latency_ms=c.latency_ms,
            jitter_ms=c.jitter_ms,
            drop_probability=c.drop_probability,
            clock_offset_ms=c.clock_offset_ms,
            rng=np.random.default_rng(self._seed),
        )

    def close(self) -> None:
        if self._clock is not None:
            self._clock.stop.set()
        super().close()

    def frame_counts(self) -> dict[str, int]:
        """Since it was opened: frames delivered, dropped on purpose, and never rendered (the host was late)."""
        clock = self._clock
        if clock is None:
            return {"delivered": 0, "dropped on purpose": 0, "never rendered": 0}
        return {"delivered": clock.frames, "dropped on purpose": clock.injected, "never rendered": clock.late}

    def notes(self) -> list[str]:
        """`collect.devices.Noted`: frames the simulator could not render in time (over 1% of them) are this
        computer's doing, not the recorder's: say so, so that they are not taken for a software fault."""
        clock = self._clock
        if clock is None or clock.late <= 0.01 * (clock.frames + clock.late + clock.injected):
            return []
        # the same words while it lasts (the page redraws a note that changes; `frame_counts` has the figures)
        return [
            f"{self.name}: over 1% of its frames were never rendered: this computer is too busy to draw them at "
            f"{self.config.rate_hz:g} Hz (a browser rendering in software, or a training run, on the same cores)"
        ]

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._check_open()
        assert self._clock is not None
        capture, seq = self._clock.wait_capture()
        rgb = self._render(self.world.snapshot())
        return Frame(self._clock.deliver(capture, seq), rgb)

    def _render(self, snapshot: WorldSnapshot) -> np.ndarray:
        raise NotImplementedError


class SimCamera(_SimSensor):
    """A D455 colour stream rendered from the scene: `front` is fixed, `wrist` rides on the gripper."""

    def __init__(self, role: Role, config: SimCameraConfig, world: SimWorld, *, seed: int) -> None:
        super().__init__(role, config, world, seed=seed)
        from collect.sim.render import CameraModel, SceneRenderer

        # the front camera never moves: its static background is drawn once and reused
        self._renderer = SceneRenderer(
            CameraModel.d455_color(config.width, config.height), static_camera=role != "wrist"
        )
        self._noise = _SensorNoise(
            config.height, config.width, sigma=1.5, rng=np.random.default_rng(seed + 7)
        )

    def camera_pose(self, snapshot: WorldSnapshot) -> np.ndarray:
        from collect.sim.render import front_camera_pose, wrist_camera_pose

        return wrist_camera_pose(snapshot.tcp_pose) if self.role == "wrist" else front_camera_pose()

    def calibration(self) -> CameraCalibration:
        """The renderer's pinhole model (no distortion) and the camera's exact pose: the wrist camera's in the
        TCP frame, the front camera's in the world."""
        from collect.sim.render import front_camera_pose, wrist_camera_pose

        m = self._renderer.camera
        if self.role == "wrist":
            pose = CameraExtrinsics.from_matrix("tcp", wrist_camera_pose(np.eye(4)))
        else:
            pose = CameraExtrinsics.from_matrix("world", front_camera_pose())
        return CameraCalibration.pinhole(
            width=m.width,
            height=m.height,
            fx=m.fx,
            fy=m.fy,
            cx=m.cx,
            cy=m.cy,
            frame_id=self.role,
            extrinsics=pose,
        )

    def _render(self, snapshot: WorldSnapshot) -> np.ndarray:
        return self._noise(self._renderer.render(snapshot, self.camera_pose(snapshot)))


class SimTactile(_SimSensor):
    """A GelSight Mini at its native ~25 Hz; the gel is pressed while the gripper holds the chip."""

    kind = "tactile"

    def __init__(self, role: Role, config: SimTactileConfig, world: SimWorld, *, seed: int) -> None:
        super().__init__(role, config, world, seed=seed)
        from collect.sim.tactile import GelSightRenderer

        self._renderer = GelSightRenderer(config.width, config.height, seed=seed)
        self._rng = np.random.default_rng(seed + 1)

    def _render(self, snapshot: WorldSnapshot) -> np.ndarray:
        return self._renderer.render(snapshot.contact, self._rng)


class SimArm(_SimDevice):
    """The xArm6's 100 Hz report stream and a servo-style command interface with the real limits.

    Commands go through the same clamps as the real arm's driver (`collect.kinematics.clamp_tcp_step` and
    `limit_joint_step`: workspace, joint limits, the per-command Cartesian step). There is no per-command joint
    step clamp: the simulated controller itself moves at most `max_joint_speed` toward the target.
    """

    def __init__(self, role: Role, config: SimArmConfig, world: SimWorld) -> None:
        super().__init__(role, world)
        self.config = config
        world.max_joint_speed = config.max_joint_speed
        self._last_t = 0
        self._seq = 0
        self.last_error = ""  # the latest rejected command, in words
        self._free_drive = False

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "arm", self.config.rate_hz)]

    def read(self, timeout_s: float = 1.0) -> ArmState:
        self._check_open()
        snap = self.world.wait_for_step(self._last_t, timeout_s)
        if snap is None:
            raise DeviceError(f"{self.name}: no state for {timeout_s:.1f} s; the simulator stopped")
        self._seq += 1
        self._last_t = snap.t_ns
        receive = max(now_ns(), snap.t_ns + int(self.config.latency_ms * 1e6))
        return ArmState(
            stamp=Stamp(capture_ns=snap.t_ns, receive_ns=receive, seq=self._seq),
            joints=snap.joints,
            joint_velocities=snap.joint_velocities,
            tcp_position=snap.tcp_pose[:3, 3].copy(),
            tcp_rotation=snap.tcp_pose[:3, :3].copy(),
            mode=2 if self._free_drive else 1,
            state=4 if self.world.halted else 2,
            error_code=0,
            link_poses=snap.link_poses,
        )

    def command_pose(self, tcp_position: np.ndarray, tcp_rotation: np.ndarray) -> np.ndarray | None:
        self._check_plugged()
        if self._free_drive:
            self.last_error = "in free drive the arm follows the operator's hand, not pose commands"
            return None
        current = self.world.snapshot().tcp_pose[:3, 3]
        # the per-step clamp of servo mode: never jump further than max_step_m in one command
        target = clamp_tcp_step(current, tcp_position, max_step_m=self.config.max_step_m)
        try:
            joints = self.world.solve_pose(target, tcp_rotation)
        except IKError as e:
            self.last_error = f"target pose unreachable: {e}"
            return None
        return self.command_joints(joints)

    def command_joints(self, joints: np.ndarray) -> np.ndarray | None:
        self._check_plugged()
        if self.world.halted:
            return None
        if self._free_drive:
            return np.array(joints, dtype=float)  # nothing is sent: the measured joints are the action
        # joint targets (a policy's actions) meet the same per-command TCP step as pose commands
        q = limit_joint_step(self.world.snapshot().joints, joints, max_step_m=self.config.max_step_m)
        self.world.set_joint_target(q)
        return q

    def free_drive(self, on: bool, *, teach_sensitivity: int = 3) -> None:
        """Free drive (the xArm's joint teaching mode 2). The simulator has no hand to move the arm, so in free
        drive it holds its pose: the free-drive input then records a still arm and the gripper control."""
        self._free_drive = on
        self.world.set_joint_target(self.world.snapshot().joints)

    def stop(self) -> None:
        self.world.halt()

    def resume(self) -> None:
        self.world.resume()


class SimGripper(_SimDevice):
    """The xArm gripper, polled at a fixed rate like the real (slow Modbus) position read."""

    def __init__(self, role: Role, config: SimGripperConfig, world: SimWorld) -> None:
        super().__init__(role, world)
        self.config = config
        world.gripper_speed = config.speed
        self._ticker: Ticker | None = None
        self._seq = 0
        self._stop = threading.Event()

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "gripper", self.config.rate_hz)]

    def open(self) -> None:
        super().open()
        self._stop.clear()
        self._ticker = Ticker(self.config.rate_hz)

    def close(self) -> None:
        self._stop.set()
        super().close()

    def read(self, timeout_s: float = 1.0) -> GripperState:
        self._check_open()
        assert self._ticker is not None
        deadline = self._ticker.next_deadline_ns()
        if not sleep_until_ns(deadline, self._stop):
            raise DeviceError(f"{self.name} closed")
        snap = self.world.snapshot()
        # the Modbus round trip: the value is sampled mid-transaction and arrives at its end
        sleep_until_ns(deadline + int(self.config.latency_ms * 1e6), self._stop)
        self._seq += 1
        stamp = Stamp(
            capture_ns=deadline + int(self.config.latency_ms * 5e5), receive_ns=now_ns(), seq=self._seq
        )
        return GripperState(stamp, position=snap.gripper_position, target=snap.gripper_target)

    def command(self, position: float) -> None:
        self.world.set_gripper_target(position)
