"""Intel RealSense D400 cameras (the rig's two D455s) through `pyrealsense2`: colour, optionally depth aligned to it.

One `rs.pipeline` per camera, opened by serial number, streams into an SDK `frame_queue`: the SDK's own thread
keeps every frame the camera sends while the rig's reading thread is busy (`wait_for_frames` would drop them),
and `read()` takes them out in order. Capture times come from the frame timestamp. In the `global_time` domain
(the D400 default: the camera clock mapped by the SDK onto the host's wall clock) they are converted onto
`collect.clock.now_ns()`'s monotonic clock. A fallback to `system_time` (no kernel UVC metadata: the time the
host received the frame) or `hardware_clock` (the camera's own clock, mapped here from arrival times) is
reported once, in plain words, in `warnings`. Drops show as gaps in the frame number (`Stamp.seq`).

    [devices.front]
    type = "realsense"
    serial = "123456789012"     # `vtam doctor` lists the connected cameras and their serials
    depth = true
    sync_mode = 1               # drives the sync cable; the wrist camera then takes sync_mode = 2
    extrinsics_parent = "link_base"
    x_m = 1.05
    y_m = -0.5
    z_m = 0.72
    roll_rad = -2.2

Extrinsics are the camera's pose on the rig, measured by the lab: `extrinsics_parent` names the /tf frame the
pose is given in ("" = not calibrated); x/y/z place the optical centre (m) and roll/pitch/yaw (rad, fixed axes,
R = Rz(yaw) Ry(pitch) Rx(roll)) turn the optical frame (x right, y down, z forward) in that frame.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from collect.clock import ClockMapper, now_ns
from collect.devices import CameraCalibration, CameraExtrinsics, DeviceError, Frame, Role, Stamp, StreamInfo
from collect.drivers import Found

if TYPE_CHECKING:
    from collect.config import BuildContext

logger = logging.getLogger(__name__)

SYNC_MODES = {0: "default (free running)", 1: "master", 2: "slave", 3: "full slave"}
POSE_FRAMES = ("world", "link_base", "link1", "link2", "link3", "link4", "link5", "link6", "tcp")
_QUEUE_FRAMES = 8  # SDK-side buffer between the camera and read(): ~270 ms at 30 fps, half its frame pool
_HW_CLOCK_WRAP_MS = 2**32 / 1000.0  # the D400 hardware clock is a 32-bit microsecond counter (~71.6 min)
_FIX_UDEV = "install librealsense's udev rules (99-realsense-libusb.rules in /etc/udev/rules.d, then replug the camera)"


@dataclass(frozen=True)
class RealSenseConfig:
    """An Intel RealSense D400 camera (the rig's D455s): colour, and optionally depth aligned to colour."""

    type: ClassVar[str] = "realsense"
    serial: str = ""  # the camera's serial number, required (`vtam doctor` lists connected cameras)
    width: int = 640  # colour pixels (aligned depth has the same size)
    height: int = 480
    rate_hz: float = (
        30.0  # frames per second, a whole number the camera offers at this size (D455: 5/15/30/60)
    )
    depth: bool = False  # also stream z16 depth aligned to colour, recorded in millimetres (needs USB3)
    sync_mode: int = 0  # inter_cam_sync_mode: 0 default (free running), 1 master, 2 slave, 3 full slave
    auto_exposure_priority: bool = False  # true lets auto exposure lower the frame rate in dim light
    start_timeout_s: float = 5.0  # the first frame after (re)starting the stream may take this long
    extrinsics_parent: str = ""  # the /tf frame the pose below is measured in; "" = pose not calibrated
    x_m: float = 0.0  # optical centre in `extrinsics_parent`, metres
    y_m: float = 0.0
    z_m: float = 0.0
    roll_rad: float = 0.0  # optical frame orientation, fixed-axis roll/pitch/yaw (URDF order)
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        from collect.config import ConfigError

        if self.serial != self.serial.strip():
            raise ConfigError(f"realsense serial {self.serial!r} has spaces around it; remove them")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"realsense width/height must be positive, got {self.width}x{self.height}")
        if self.rate_hz <= 0 or self.rate_hz != int(self.rate_hz):
            raise ConfigError(
                f"realsense rate_hz = {self.rate_hz}: the SDK takes a whole frame rate the camera offers, "
                "e.g. 30.0 (D455 colour: 5, 15, 30 or 60)"
            )
        if self.sync_mode not in SYNC_MODES:
            modes = ", ".join(f"{k} {v}" for k, v in SYNC_MODES.items())
            raise ConfigError(
                f"realsense sync_mode = {self.sync_mode} is not a D400 sync mode; use one of {modes}"
            )
        if self.start_timeout_s <= 0:
            raise ConfigError(f"realsense start_timeout_s must be positive, got {self.start_timeout_s}")
        if self.extrinsics_parent not in ("", *POSE_FRAMES):
            raise ConfigError(
                f"realsense extrinsics_parent = {self.extrinsics_parent!r} is not a frame of the rig; use one of "
                f'{", ".join(POSE_FRAMES)}, or "" when the camera\'s pose is not calibrated'
            )
        pose = (self.x_m, self.y_m, self.z_m, self.roll_rad, self.pitch_rad, self.yaw_rad)
        if not self.extrinsics_parent and any(pose):
            raise ConfigError(
                "realsense x_m..yaw_rad give a camera pose but extrinsics_parent is empty; set it to the frame the "
                'pose was measured in (e.g. "link_base" for a fixed camera, "tcp" on the wrist)'
            )

    def build(self, role: Role, ctx: BuildContext) -> RealSenseCamera:
        from collect.config import ConfigError

        if not self.serial:
            raise ConfigError(
                f"devices.{role}.serial is empty: set it to the camera's serial number (`vtam doctor` lists the "
                "connected RealSense cameras and their serials)"
            )
        return RealSenseCamera(role, self)

    def extrinsics(self) -> CameraExtrinsics | None:
        """The configured pose of the camera on the rig, or None when it is not calibrated."""
        if not self.extrinsics_parent:
            return None
        from collect.geometry import rpy_matrix, transform

        pose = transform(
            rpy_matrix(self.roll_rad, self.pitch_rad, self.yaw_rad), (self.x_m, self.y_m, self.z_m)
        )
        return CameraExtrinsics.from_matrix(self.extrinsics_parent, pose)


class FrameClock:
    """Maps one camera's frame timestamps (ms, in the frame's timestamp domain) onto `now_ns()`'s clock."""

    def __init__(self) -> None:
        self._mapper = ClockMapper()
        self._last_ms: float | None = None
        self._wraps = 0

    def reset(self) -> None:
        """Forget the device clock (it restarts with the camera)."""
        self._mapper = ClockMapper()
        self._last_ms = None
        self._wraps = 0

    def capture_ns(self, domain: str, timestamp_ms: float, receive_ns: int) -> int:
        if domain in ("global_time", "system_time"):
            # Both are host wall-clock (time.time()) milliseconds while now_ns() is monotonic; their offset is
            # read per frame, not once at open, so a wall-clock step moves capture and offset together.
            return round(timestamp_ms * 1e6) - (time.time_ns() - now_ns())
        # hardware_clock: the camera's counter, unwrapped, and mapped from the fastest arrivals (it is then late
        # by the smallest transport latency seen, a few ms over USB3)
        if self._last_ms is not None and timestamp_ms < self._last_ms - _HW_CLOCK_WRAP_MS / 2:
            self._wraps += 1
        self._last_ms = timestamp_ms
        return self._mapper.to_host(round((timestamp_ms + self._wraps * _HW_CLOCK_WRAP_MS) * 1e6), receive_ns)


class RealSenseCamera:
    """One D400 camera read through its own pipeline; a `ColorCamera`, `Calibrated` and `Noted`."""

    def __init__(self, role: Role, config: RealSenseConfig) -> None:
        self.role = role
        self.config = config
        self.name = f"RealSense {config.serial}"
        self.warnings: list[str] = []  # what the operator should know, each said once (USB 2, clock domain)
        self._who = f"{role} camera (RealSense serial {config.serial})"
        self._rs: Any = None
        self._ctx: Any = None
        self._pipe: Any = None
        self._queue: Any = None
        self._align: Any = None
        self._depth_to_mm = 1.0
        self._calibration: CameraCalibration | None = None
        self._clock = FrameClock()
        self._domain = ""
        self._failed: str | None = None  # why the stream stopped; the next read() restarts it
        self._starting = True  # the next frame is the first after a (re)start
        self._lock = threading.Lock()

    # ---- Device -------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        c = self.config
        return [StreamInfo(self.role, "image", c.rate_hz, width=c.width, height=c.height, has_depth=c.depth)]

    def open(self) -> None:
        with self._lock:
            if self._pipe is not None:
                return
            self._rs = _import_sdk(self._who)
            try:
                self._ctx = self._rs.context()
            except RuntimeError as e:
                raise DeviceError(f"{self._who}: the RealSense SDK cannot start ({e}); {_FIX_UDEV}") from e
            device = self._find_device()
            self._check_connection(device)
            self._configure(device)
            self._start()

    def close(self) -> None:
        with self._lock:
            self._stop_pipeline()
            self._rs = None

    def notes(self) -> list[str]:
        """`collect.devices.Noted`: what the operator should know (USB 2, clock domain, restarts)."""
        return list(self.warnings)

    def calibration(self) -> CameraCalibration | None:
        """The colour stream's intrinsics from the SDK (None until opened), with the configured extrinsics."""
        return self._calibration

    # ---- ColorCamera --------------------------------------------------------------------------------------
    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._rs is None:
            raise DeviceError(f"{self._who} is not open; open the rig before reading it")
        if self._failed is not None:
            self._restart()
        wait_s = max(timeout_s, self.config.start_timeout_s) if self._starting else timeout_s
        deadline = time.monotonic() + wait_s
        while True:
            remaining_ms = max(1, round((deadline - time.monotonic()) * 1000))
            try:
                ok, frame = self._queue.try_wait_for_frame(remaining_ms)
            except RuntimeError as e:  # the SDK's "Frame didn't arrive within ..." and device errors
                raise self._fail(str(e)) from e
            if not ok:
                raise self._fail(f"no frame for {wait_s:.1f} s")
            try:
                out = self._to_frame(frame, now_ns())
            except RuntimeError as e:  # one unreadable frame; the stream itself goes on
                raise DeviceError(f"{self._who}: a frame could not be read ({_explain(str(e))})") from e
            if out is not None:
                self._starting = False
                return out
            if time.monotonic() >= deadline:  # only partial framesets (depth without colour) arrived
                raise self._fail(f"no colour frame for {wait_s:.1f} s")

    # ---- opening ------------------------------------------------------------------------------------------
    def _connected(self) -> list[tuple[str, Any]]:
        rs = self._rs
        try:
            devices = list(self._ctx.query_devices())
        except RuntimeError as e:
            raise DeviceError(f"{self._who}: listing RealSense cameras failed ({e}); {_FIX_UDEV}") from e
        return [(_info(rs, d, "serial_number"), d) for d in devices]

    def _find_device(self) -> Any:
        connected = self._connected()
        for serial, device in connected:
            if serial == self.config.serial:
                return device
        if not connected:
            raise DeviceError(
                f"{self._who}: no RealSense camera is connected. Check its USB cable (a USB3 port) and that this "
                f"user may open it: {_FIX_UDEV}. `vtam doctor` checks both"
            )
        listing = "; ".join(
            f"{serial} ({_info(self._rs, d, 'name')}, USB {_info(self._rs, d, 'usb_type_descriptor') or '?'})"
            for serial, d in connected
        )
        raise DeviceError(
            f"{self._who} is not connected. Connected RealSense cameras: {listing}. Set devices.{self.role}.serial "
            "to the right one (`vtam doctor` lists them with their details)"
        )

    def _check_connection(self, device: Any) -> None:
        rs, c = self._rs, self.config
        usb = _info(rs, device, "usb_type_descriptor")
        if usb.startswith("2"):
            what = f"{c.width}x{c.height} at {c.rate_hz:g} fps"
            fix = "plug it into a USB3 port (blue or marked SS) with a USB3 cable, directly or via a powered hub"
            if c.depth:
                raise DeviceError(
                    f"{self._who} is connected over USB {usb}: colour + depth {what} needs USB3; {fix}"
                )
            self._warn(
                f"{self._who} is connected over USB {usb}: colour {what} will drop frames or fail; {fix}"
            )
        firmware = _info(rs, device, "firmware_version")
        recommended = _info(rs, device, "recommended_firmware_version")
        if firmware and recommended and _version(firmware) < _version(recommended):
            self._warn(
                f"{self._who}: firmware {firmware} is older than {recommended}, the version this SDK recommends; "
                "update it (rs-fw-update or the RealSense Viewer)"
            )

    def _configure(self, device: Any) -> None:
        """Sensor options, set before streaming: global time on, auto-exposure priority, hardware sync mode."""
        rs, c = self._rs, self.config
        try:
            sensors = list(device.query_sensors())
            for sensor in sensors:
                if sensor.supports(rs.option.global_time_enabled):
                    sensor.set_option(rs.option.global_time_enabled, 1.0)
            color = device.first_color_sensor()
            if color.supports(rs.option.auto_exposure_priority):
                color.set_option(rs.option.auto_exposure_priority, 1.0 if c.auto_exposure_priority else 0.0)
            elif not c.auto_exposure_priority:
                self._warn(
                    f"{self._who}: auto-exposure priority cannot be turned off; fps may drop in dim light"
                )
            depth = device.first_depth_sensor()
            if depth.supports(rs.option.inter_cam_sync_mode):
                # set even to 0: the camera keeps the mode a previous program left until it powers off
                if depth.get_option(rs.option.inter_cam_sync_mode) != c.sync_mode:
                    depth.set_option(rs.option.inter_cam_sync_mode, float(c.sync_mode))
            elif c.sync_mode != 0:
                raise DeviceError(
                    f"{self._who} has no hardware sync (inter_cam_sync_mode); set devices.{self.role}.sync_mode = 0"
                )
        except RuntimeError as e:
            raise DeviceError(f"{self._who}: setting up the camera failed: {_explain(str(e))}") from e

    def _start(self) -> None:
        rs, c = self._rs, self.config
        config = rs.config()
        config.enable_device(c.serial)
        config.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, int(c.rate_hz))
        if c.depth:
            config.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, int(c.rate_hz))
        queue = rs.frame_queue(_QUEUE_FRAMES)
        pipe = rs.pipeline(self._ctx)
        try:
            profile = pipe.start(config, queue)
        except RuntimeError as e:
            mode = f"colour{' + depth' if c.depth else ''} {c.width}x{c.height} at {c.rate_hz:g} fps"
            raise DeviceError(f"{self._who}: cannot start {mode}: {_explain(str(e))}") from e
        try:
            device = profile.get_device()
            if c.depth:
                self._depth_to_mm = float(device.first_depth_sensor().get_depth_scale()) * 1000.0
                self._align = rs.align(rs.stream.color)
            intrinsics = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        except RuntimeError as e:
            with contextlib.suppress(RuntimeError):
                pipe.stop()
            raise DeviceError(f"{self._who}: reading the stream setup failed: {_explain(str(e))}") from e
        self._calibration = _calibration(intrinsics, frame_id=self.role, extrinsics=c.extrinsics())
        self._pipe, self._queue = pipe, queue
        self._starting = True

    def _stop_pipeline(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            with contextlib.suppress(RuntimeError):  # an unplugged camera cannot be stopped cleanly
                pipe.stop()

    # ---- failures -----------------------------------------------------------------------------------------
    def _fail(self, reason: str) -> DeviceError:
        """Mark the stream failed (the next read() restarts it) and say what happened and what to check."""
        with self._lock:
            self._failed = reason
            self._stop_pipeline()
            connected = self._ctx is not None and self._is_connected()
        if not connected:
            return DeviceError(
                f"{self._who} was disconnected mid-stream ({reason}); check its USB cable and port (USB3): "
                "the stream restarts when the camera is back"
            )
        return DeviceError(
            f"{self._who} stopped streaming though it is still connected ({reason}); check the USB3 cable and hub "
            "and that no other program (realsense-viewer) uses the camera: restarting the stream"
        )

    def _is_connected(self) -> bool:
        try:
            return any(serial == self.config.serial for serial, _ in self._connected())
        except DeviceError:
            return False

    def _restart(self) -> None:
        with self._lock:
            reason = self._failed
            self._stop_pipeline()
            try:
                device = self._find_device()
            except DeviceError as e:
                raise DeviceError(
                    f"{self._who} is still disconnected; reconnect it (USB3 port and cable): the stream restarts "
                    "by itself when it is back"
                ) from e
            self._configure(device)
            self._start()
            self._failed = None
            self._clock.reset()
        self._warn(f"{self._who}: the stream was restarted after: {reason}", once=False)

    # ---- frames -------------------------------------------------------------------------------------------
    def _to_frame(self, frame: Any, receive_ns: int) -> Frame | None:
        rs = self._rs
        depth: np.ndarray | None = None
        if frame.is_frameset():
            frames = frame.as_frameset()
            if self._align is not None:
                frames = self._align.process(frames)
                aligned = frames.get_depth_frame()
                if aligned:
                    depth = self._millimetres(np.asanyarray(aligned.get_data()))
            color = frames.get_color_frame()
        else:
            color = frame if frame.get_profile().stream_type() == rs.stream.color else None
        if not color:
            return None
        rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        domain = _enum_name(color.get_frame_timestamp_domain())
        if domain != self._domain:
            self._on_domain(domain)
        capture = self._clock.capture_ns(domain, float(color.get_timestamp()), receive_ns)
        stamp = Stamp(capture_ns=capture, receive_ns=receive_ns, seq=int(color.get_frame_number()))
        return Frame(stamp, rgb, depth)

    def _millimetres(self, raw: np.ndarray) -> np.ndarray:
        if abs(self._depth_to_mm - 1.0) < 1e-9:  # the D455's default depth unit is 1 mm
            return np.array(raw, dtype=np.uint16, copy=True)
        return np.clip(np.rint(raw * self._depth_to_mm), 0, 65535).astype(np.uint16)

    def _on_domain(self, domain: str) -> None:
        """Say once, in words, when frames leave (or return to) the global_time domain."""
        previous, self._domain = self._domain, domain
        if domain == "hardware_clock" or previous == "hardware_clock":
            self._clock.reset()
        if domain == "global_time" and not previous:
            return
        if domain == "system_time":
            self._warn(
                f"{self._who}: frame timestamps are in system_time, not global_time: kernel UVC metadata missing: "
                "timestamps are the host's receive time (late by the USB transfer, with its jitter). Check "
                "librealsense's udev rules and the kernel's UVC metadata support (its Linux installation guide)"
            )
        elif domain == "hardware_clock":
            self._warn(
                f"{self._who}: frame timestamps are the camera's hardware clock, not global_time (this firmware "
                "lacks global time): mapped onto the host clock from arrival times, late by the shortest USB "
                "latency. Update the firmware"
            )
        else:
            self._warn(f"{self._who}: frame timestamps are back in global_time (was {previous})")

    def _warn(self, message: str, *, once: bool = True) -> None:
        if once and message in self.warnings:
            return
        self.warnings.append(message)
        del self.warnings[:-50]  # a flaky cable restarting all day must not grow it without bound
        logger.warning(message)


def discover() -> list[Found]:
    """Every connected RealSense camera for `vtam doctor`, with what is wrong with each (USB 2, old firmware).

    Returns [] when none is connected; raises DeviceError with the fix when the SDK cannot load or list."""
    rs = _import_sdk("RealSense cameras")
    try:
        devices = list(rs.context().query_devices())
    except RuntimeError as e:
        raise DeviceError(f"listing RealSense cameras failed ({e}); {_FIX_UDEV}") from e
    found: list[Found] = []
    for device in devices:
        keys = (
            "name",
            "serial_number",
            "firmware_version",
            "recommended_firmware_version",
            "usb_type_descriptor",
        )
        info = {key: _info(rs, device, key) for key in (*keys, "product_line")}
        problems: list[str] = []
        usb = info["usb_type_descriptor"]
        if usb.startswith("2"):
            problems.append(
                f"connected over USB {usb}: 30 fps colour + depth needs USB3; use a USB3 port (blue or SS) and cable"
            )
        firmware, recommended = info["firmware_version"], info["recommended_firmware_version"]
        if firmware and recommended and _version(firmware) < _version(recommended):
            problems.append(
                f"firmware {firmware} is older than {recommended} (this SDK's recommendation); update it with "
                "rs-fw-update or the RealSense Viewer"
            )
        if info["product_line"] and info["product_line"] != "D400":
            problems.append(
                f"a {info['product_line']} camera: this driver is written for the D400 series (D455)"
            )
        details = {
            "firmware": firmware,
            "recommended_firmware": recommended,
            "usb": usb,
            "product_line": info["product_line"],
        }
        name = info["name"] or "Intel RealSense"
        found.append(
            Found("camera", name, info["serial_number"], {k: v for k, v in details.items() if v}, problems)
        )
    return found


# ---- SDK helpers ----------------------------------------------------------------------------------------------
def _import_sdk(who: str) -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # also the wheel's own OSError-turned-ImportError for libusb / libudev
        if ".so" in str(e):
            fix = "install the system libraries it needs: sudo apt install libusb-1.0-0 libudev1"
        else:
            fix = "install it into this environment: pip install pyrealsense2 (wheels for Python 3.10-3.13)"
        raise DeviceError(f"{who}: the RealSense SDK (pyrealsense2) cannot be loaded ({e}); {fix}") from e
    return rs


def _info(rs: Any, device: Any, key: str) -> str:
    """A camera_info field as a string, "" when the camera does not report it."""
    field = getattr(rs.camera_info, key)
    try:
        return str(device.get_info(field)) if device.supports(field) else ""
    except RuntimeError:
        return ""


def _enum_name(value: Any) -> str:
    # str() of an SDK enum is "timestamp_domain.global_time"; `.name` is unreliable (camera_info has a member
    # called `name`, which shadows it)
    return str(value).rsplit(".", 1)[-1]


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text))


def _explain(error: str) -> str:
    """The SDK's error with what to check, for the failures an operator meets."""
    lowered = error.lower()
    if "couldn't resolve requests" in lowered:
        return (
            f"{error}: the camera does not offer this size/rate (on USB 2 it offers less); check width, height "
            "and rate_hz against what realsense-viewer lists, and use a USB3 port"
        )
    if "busy" in lowered:
        return f"{error}: another program holds the camera (realsense-viewer, another vtam); close it"
    if "permission" in lowered or "access" in lowered or "power state" in lowered:
        return f"{error}: this user may not open the camera; {_FIX_UDEV}"
    if "no device connected" in lowered or "no such device" in lowered:
        return f"{error}: the camera is gone; check its USB cable"
    return error


_DISTORTION_MODELS = {
    # the Brown-Conrady variants are published as plumb_bob, as realsense-ros does (the inverse variant's
    # coefficients map the other way; `vendor_model` keeps the SDK's name so a reader can tell)
    "none": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "modified_brown_conrady": "plumb_bob",
    "inverse_brown_conrady": "plumb_bob",
    "kannala_brandt4": "kannala_brandt",
}


def _calibration(intrinsics: Any, *, frame_id: str, extrinsics: CameraExtrinsics | None) -> CameraCalibration:
    vendor = _enum_name(intrinsics.model)
    model = _DISTORTION_MODELS.get(vendor, "plumb_bob")
    coeffs = [float(c) for c in intrinsics.coeffs]
    if vendor == "none" or vendor not in _DISTORTION_MODELS:  # e.g. ftheta: no Foxglove model, say none
        coeffs = [0.0] * 5
    D = tuple(coeffs[:4] if model == "kannala_brandt" else (coeffs + [0.0] * 5)[:5])
    return CameraCalibration.pinhole(
        width=int(intrinsics.width),
        height=int(intrinsics.height),
        fx=float(intrinsics.fx),
        fy=float(intrinsics.fy),
        cx=float(intrinsics.ppx),
        cy=float(intrinsics.ppy),
        frame_id=frame_id,
        D=D,
        distortion_model=model,
        extrinsics=extrinsics,
        vendor_model=vendor,
    )
