"""A fake `pyrealsense2`: the parts of the SDK the RealSense driver uses, under their real names and signatures,
raising the SDK's RuntimeErrors with its messages, backed by simulated D455s that stream from a thread.

    from tests.fakes import pyrealsense2 as fake_rs
    fake_rs.reset()
    camera = fake_rs.plug(fake_rs.FakeCamera("123456789012"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_rs)

What the SDK does and the fake mimics: frames delivered in the global_time domain when the camera has UVC
metadata and global time is on (the D400 default), hardware_clock when global time is off or unsupported,
system_time (the host's arrival time) without metadata; frame numbers counting every frame the camera made, so
drops are gaps; depth in units of the depth scale, from a viewpoint that `align` maps onto colour; unplugged
cameras vanish from `query_devices()` and their queues stop filling; `pipeline.start` fails with "No device
connected" or "Couldn't resolve requests" (e.g. colour + depth over USB 2).

Test controls, on `FakeCamera` (not SDK API): `metadata`, `global_time_supported`, `usb`, `firmware`,
`depth_scale`, `skip_frames(n)`, `stall()` / `resume()`, `unplug()` / `replug()`, `hw_clock_start_ms`,
`capture_wall_ns` (the true capture time of each frame number).
"""

from __future__ import annotations

import collections
import enum
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

__version__ = "2.59.1"


class camera_info(enum.Enum):
    name = 0  # type: ignore[assignment]  # as in the SDK, it shadows Enum.name
    serial_number = 1
    firmware_version = 2
    recommended_firmware_version = 3
    physical_port = 4
    product_id = 6
    usb_type_descriptor = 9
    product_line = 10


class option(enum.Enum):
    enable_auto_exposure = 10
    frames_queue_size = 19
    auto_exposure_priority = 24
    depth_units = 33
    inter_cam_sync_mode = 42
    global_time_enabled = 53


class stream(enum.Enum):
    any = 0
    depth = 1
    color = 2
    infrared = 3


class format(enum.Enum):
    any = 0
    z16 = 1
    rgb8 = 5
    bgr8 = 6


class timestamp_domain(enum.Enum):
    hardware_clock = 0
    system_time = 1
    global_time = 2


class distortion(enum.Enum):
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


class frame_metadata_value(enum.Enum):
    frame_counter = 0
    frame_timestamp = 1
    sensor_timestamp = 2
    time_of_arrival = 8


_RATES = (5, 15, 30, 60)
_COLOUR_RGB = (200, 100, 50)
_BASELINE_PX = 3  # the depth imager sits beside the colour one: unaligned depth is shifted by this much
_HUB: list[FakeCamera] = []
_HUB_LOCK = threading.Lock()


def reset() -> None:
    """Unplug every camera and stop every stream (between tests)."""
    with _HUB_LOCK:
        cameras = list(_HUB)
        _HUB.clear()
    for camera in cameras:
        camera.unplug()


def plug(camera: FakeCamera) -> FakeCamera:
    camera.replug()
    return camera


def depth_mm(width: int, height: int) -> np.ndarray:
    """The scene's true depth in the colour camera's view: a slope, 500 mm + 2 mm per column."""
    return np.broadcast_to(500 + 2 * np.arange(width, dtype=np.int64), (height, width)).copy()


class FakeCamera:
    """The physical camera: identity, USB link, options and the stream it produces."""

    def __init__(
        self,
        serial: str,
        *,
        name: str = "Intel RealSense D455",
        usb: str = "3.2",
        firmware: str = "5.16.0.1",
        recommended_firmware: str = "5.16.0.1",
        product_line: str = "D400",
        latency_ms: float = 4.0,
    ) -> None:
        self.info = {
            camera_info.name: name,
            camera_info.serial_number: serial,
            camera_info.firmware_version: firmware,
            camera_info.recommended_firmware_version: recommended_firmware,
            camera_info.physical_port: f"/sys/devices/pci0000:00/usb2/{serial}",
            camera_info.product_id: "0B5C",
            camera_info.usb_type_descriptor: usb,
            camera_info.product_line: product_line,
        }
        self.metadata = True  # the kernel delivers UVC metadata (else frames fall back to system_time)
        self.global_time_supported = True
        self.depth_scale = 0.001  # metres per depth unit
        self.latency_ms = latency_ms
        self.hw_clock_start_ms = 1_000.0  # the hardware clock's reading when the camera powers up
        self.capture_wall_ns: dict[int, int] = {}  # frame number -> true capture time (time.time_ns clock)
        self.connected = False
        self.streaming = False
        self.generation = 0
        self._skip = 0
        self._stalled = False
        self._frame_number = 0
        self._boot = time.monotonic()
        self.color_sensor = color_sensor(self)
        self.depth_sensor = depth_sensor(self)

    @property
    def serial(self) -> str:
        return self.info[camera_info.serial_number]

    @property
    def usb(self) -> str:
        return self.info[camera_info.usb_type_descriptor]

    @usb.setter
    def usb(self, value: str) -> None:
        self.info[camera_info.usb_type_descriptor] = value

    # ---- test controls ---------------------------------------------------------------------------------
    def skip_frames(self, n: int) -> None:
        """The next `n` frames are made (numbered) but never reach the host."""
        self._skip += n

    def stall(self) -> None:
        """Still on USB, but frames stop arriving (a marginal cable, a firmware hang)."""
        self._stalled = True

    def resume(self) -> None:
        self._stalled = False

    def unplug(self) -> None:
        self.generation += 1  # streams started before are dead, even once it is back
        self.connected = False
        self.streaming = False
        with _HUB_LOCK:
            if self in _HUB:
                _HUB.remove(self)

    def replug(self) -> None:
        """Plugged (back) in: the camera reboots, so its frame counter and clock start over."""
        self._frame_number = 0
        self._boot = time.monotonic()
        self._stalled = False
        self.generation += 1
        self.connected = True
        with _HUB_LOCK:
            if self not in _HUB:
                _HUB.append(self)

    # ---- what the pipeline uses --------------------------------------------------------------------------
    def supports_profile(self, kind: stream, width: int, height: int, fmt: format, fps: int) -> bool:
        if fps not in _RATES or width <= 0 or height <= 0:
            return False
        if kind == stream.color:
            return fmt in (format.rgb8, format.bgr8) and (not self.usb.startswith("2") or fps <= 30)
        return kind == stream.depth and fmt == format.z16

    def domain(self) -> timestamp_domain:
        if not self.metadata:
            return timestamp_domain.system_time
        enabled = self.global_time_supported and self.color_sensor.options[option.global_time_enabled] == 1.0
        return timestamp_domain.global_time if enabled else timestamp_domain.hardware_clock

    def next_frame(self) -> tuple[int, bool]:
        """Number the next frame; False when it is dropped before reaching the host."""
        self._frame_number += 1
        if self._skip > 0:
            self._skip -= 1
            return self._frame_number, False
        return self._frame_number, not self._stalled

    def hardware_ms(self, monotonic_s: float) -> float:
        return (self.hw_clock_start_ms + (monotonic_s - self._boot) * 1000.0) % (2**32 / 1000.0)

    def intrinsics(self, width: int, height: int) -> intrinsics:
        i = intrinsics()
        i.width, i.height = width, height
        i.fx, i.fy = 0.6 * width, 0.6 * width + 0.5
        i.ppx, i.ppy = width / 2 + 1.25, height / 2 - 0.75
        i.model = distortion.inverse_brown_conrady
        i.coeffs = [-0.0551, 0.0643, -0.00081, 0.00068, -0.0207]
        return i


# ---- device, sensors -----------------------------------------------------------------------------------------
class sensor:
    _OPTIONS: ClassVar[dict[option, tuple[float, float, float]]] = {}  # option -> (min, max, default)

    def __init__(self, camera: FakeCamera, name: str) -> None:
        self._camera = camera
        self._name = name
        self.options = {o: default for o, (_, _, default) in self._OPTIONS.items()}

    @property
    def name(self) -> str:
        return self._name

    def supports(self, what: option | camera_info) -> bool:
        if isinstance(what, camera_info):
            return what == camera_info.name
        return what in self.options

    def get_info(self, what: camera_info) -> str:
        if what != camera_info.name:
            raise RuntimeError(f"Selected camera info ({what}) is not supported")
        return self._name

    def get_option(self, what: option) -> float:
        self._check(what)
        return self.options[what]

    def set_option(self, what: option, value: float) -> None:
        self._check(what)
        low, high, _ = self._OPTIONS[what]
        if not low <= value <= high:
            raise RuntimeError(
                f"set_option(...) failed: value {value} out of range [{low}, {high}] for {what}"
            )
        self.options[what] = float(value)

    def _check(self, what: option) -> None:
        if not self._camera.connected:
            raise RuntimeError("set_xu(id=1) failed! Last Error: No such device")
        if what not in self.options:
            raise RuntimeError(f"object doesn't support option #{what.value}")


class color_sensor(sensor):
    _OPTIONS: ClassVar[dict[option, tuple[float, float, float]]] = {
        option.enable_auto_exposure: (0, 1, 1),
        option.auto_exposure_priority: (0, 1, 1),
        option.global_time_enabled: (0, 1, 1),
        option.frames_queue_size: (0, 32, 16),
    }

    def __init__(self, camera: FakeCamera) -> None:
        super().__init__(camera, "RGB Camera")

    def supports(self, what: option | camera_info) -> bool:
        if what == option.global_time_enabled and not self._camera.global_time_supported:
            return False
        return super().supports(what)


class depth_sensor(sensor):
    _OPTIONS: ClassVar[dict[option, tuple[float, float, float]]] = {
        option.enable_auto_exposure: (0, 1, 1),
        option.global_time_enabled: (0, 1, 1),
        option.inter_cam_sync_mode: (0, 260, 0),
        option.depth_units: (1e-6, 0.01, 0.001),
    }

    def __init__(self, camera: FakeCamera) -> None:
        super().__init__(camera, "Stereo Module")

    def get_depth_scale(self) -> float:
        return self._camera.depth_scale


class device:
    def __init__(self, camera: FakeCamera) -> None:
        self._camera = camera

    def supports(self, what: camera_info) -> bool:
        return what in self._camera.info

    def get_info(self, what: camera_info) -> str:
        if what not in self._camera.info:
            raise RuntimeError(f"Selected camera info ({what}) is not supported")
        return self._camera.info[what]

    def query_sensors(self) -> list[sensor]:
        return [self._camera.depth_sensor, self._camera.color_sensor]

    @property
    def sensors(self) -> list[sensor]:
        return self.query_sensors()

    def first_depth_sensor(self) -> depth_sensor:
        return self._camera.depth_sensor

    def first_color_sensor(self) -> color_sensor:
        return self._camera.color_sensor


class device_list(list[device]):
    def size(self) -> int:
        return len(self)

    def front(self) -> device:
        return self[0]

    def back(self) -> device:
        return self[-1]


class context:
    backend_error: str | None = None  # set by a test: query_devices() raises it (libusb cannot start)

    def __init__(self) -> None:
        if context.backend_error is not None:
            raise RuntimeError(context.backend_error)

    def query_devices(self) -> device_list:
        if context.backend_error is not None:
            raise RuntimeError(context.backend_error)
        with _HUB_LOCK:
            return device_list(device(c) for c in _HUB if c.connected)

    @property
    def devices(self) -> device_list:
        return self.query_devices()


# ---- frames and profiles ---------------------------------------------------------------------------------------
class intrinsics:
    def __init__(self) -> None:
        self.width = self.height = 0
        self.ppx = self.ppy = self.fx = self.fy = 0.0
        self.model = distortion.none
        self.coeffs = [0.0] * 5


class stream_profile:
    def __init__(
        self, kind: stream, fmt: format, width: int, height: int, fps: int, camera: FakeCamera
    ) -> None:
        self._kind, self._format, self._fps = kind, fmt, fps
        self._width, self._height = width, height
        self._camera = camera

    def stream_type(self) -> stream:
        return self._kind

    def format(self) -> format:
        return self._format

    def fps(self) -> int:
        return self._fps

    def is_video_stream_profile(self) -> bool:
        return True

    def as_video_stream_profile(self) -> video_stream_profile:
        return video_stream_profile(
            self._kind, self._format, self._width, self._height, self._fps, self._camera
        )


class video_stream_profile(stream_profile):
    def width(self) -> int:
        return self._width

    def height(self) -> int:
        return self._height

    def get_intrinsics(self) -> intrinsics:
        return self._camera.intrinsics(self._width, self._height)


class frame:
    """A frame handle; an empty one (no data) is falsy, as the SDK's are."""

    def __init__(
        self,
        profile: stream_profile | None = None,
        data: np.ndarray | None = None,
        *,
        number: int = 0,
        timestamp_ms: float = 0.0,
        domain: timestamp_domain = timestamp_domain.hardware_clock,
        metadata: dict[frame_metadata_value, int] | None = None,
    ) -> None:
        self._profile, self._data = profile, data
        self._number, self._timestamp, self._domain = number, timestamp_ms, domain
        self._metadata = metadata or {}

    def __bool__(self) -> bool:
        return self._data is not None

    def get_data(self) -> np.ndarray:
        if self._data is None:
            raise RuntimeError('null pointer passed for argument "frame_ref"')
        return self._data

    def get_timestamp(self) -> float:
        return self._timestamp

    def get_frame_timestamp_domain(self) -> timestamp_domain:
        return self._domain

    def get_frame_number(self) -> int:
        return self._number

    def get_profile(self) -> stream_profile:
        assert self._profile is not None
        return self._profile

    def supports_frame_metadata(self, what: frame_metadata_value) -> bool:
        return what in self._metadata

    def get_frame_metadata(self, what: frame_metadata_value) -> int:
        if what not in self._metadata:
            raise RuntimeError(f"metadata not available: {what}")
        return self._metadata[what]

    def is_frameset(self) -> bool:
        return False


class video_frame(frame):
    def get_width(self) -> int:
        return int(self.get_data().shape[1])

    def get_height(self) -> int:
        return int(self.get_data().shape[0])


class depth_frame(video_frame):
    def __init__(self, *args: Any, aligned: np.ndarray | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._aligned = aligned  # what `align` makes of it: the same depths seen from the colour camera


class composite_frame(frame):
    def __init__(self, frames: list[frame]) -> None:
        first = frames[0]
        super().__init__(
            first._profile,
            first._data,
            number=first._number,
            timestamp_ms=first._timestamp,
            domain=first._domain,
            metadata=first._metadata,
        )
        self._frames = frames

    def is_frameset(self) -> bool:
        return True

    def as_frameset(self) -> composite_frame:
        return self

    def size(self) -> int:
        return len(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Any:
        return iter(self._frames)

    def get_color_frame(self) -> video_frame:
        found = [f for f in self._frames if f.get_profile().stream_type() == stream.color]
        return found[0] if found else video_frame()  # type: ignore[return-value]

    def get_depth_frame(self) -> depth_frame:
        found = [f for f in self._frames if f.get_profile().stream_type() == stream.depth]
        return found[0] if found else depth_frame()  # type: ignore[return-value]


class align:
    def __init__(self, align_to: stream) -> None:
        self._to = align_to

    def process(self, frames: composite_frame) -> composite_frame:
        out: list[frame] = []
        for f in frames:
            if isinstance(f, depth_frame) and f._aligned is not None and self._to == stream.color:
                f = depth_frame(
                    f._profile,
                    f._aligned,
                    number=f._number,
                    timestamp_ms=f._timestamp,
                    domain=f._domain,
                    metadata=f._metadata,
                )
            out.append(f)
        return composite_frame(out)


class frame_queue:
    """Bounded; when full the oldest frame is dropped."""

    def __init__(self, capacity: int = 1, keep_frames: bool = False) -> None:
        self._frames: collections.deque[frame] = collections.deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._capacity = capacity

    def enqueue(self, f: frame) -> None:
        with self._cond:
            self._frames.append(f)
            self._cond.notify()

    __call__ = enqueue

    def try_wait_for_frame(self, timeout_ms: int = 5000) -> tuple[bool, frame]:
        with self._cond:
            if not self._cond.wait_for(lambda: len(self._frames) > 0, timeout_ms / 1000.0):
                return False, frame()
            return True, self._frames.popleft()

    def wait_for_frame(self, timeout_ms: int = 5000) -> frame:
        ok, f = self.try_wait_for_frame(timeout_ms)
        if not ok:
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        return f

    def poll_for_frame(self) -> frame:
        with self._cond:
            return self._frames.popleft() if self._frames else frame()

    def capacity(self) -> int:
        return self._capacity


# ---- config, pipeline -------------------------------------------------------------------------------------------
class config:
    def __init__(self) -> None:
        self.serial: str | None = None
        self.streams: dict[stream, tuple[int, int, format, int]] = {}

    def enable_device(self, serial: str) -> None:
        self.serial = serial

    def enable_stream(
        self, stream_type: stream, width: int, height: int, fmt: format, framerate: int
    ) -> None:
        self.streams[stream_type] = (width, height, fmt, framerate)


class pipeline_profile:
    def __init__(self, camera: FakeCamera, profiles: dict[stream, video_stream_profile]) -> None:
        self._camera, self._profiles = camera, profiles

    def get_device(self) -> device:
        return device(self._camera)

    def get_stream(self, stream_type: stream, stream_index: int = -1) -> stream_profile:
        if stream_type not in self._profiles:
            raise RuntimeError("Profile does not contain the requested stream")
        return self._profiles[stream_type]

    def get_streams(self) -> list[stream_profile]:
        return list(self._profiles.values())


class pipeline:
    def __init__(self, ctx: context | None = None) -> None:
        self._ctx = ctx or context()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._camera: FakeCamera | None = None
        self._profile: pipeline_profile | None = None

    def start(self, cfg: config, sink: frame_queue | Callable[[frame], None]) -> pipeline_profile:
        if self._thread is not None:
            raise RuntimeError("start() cannot be called before stop()")
        candidates = [d._camera for d in self._ctx.query_devices()]
        if cfg.serial is not None:
            candidates = [c for c in candidates if c.serial == cfg.serial]
        if not candidates:
            raise RuntimeError("No device connected")
        camera = candidates[0]
        if camera.streaming:
            raise RuntimeError("xioctl(VIDIOC_S_FMT) failed, errno=16 Last Error: Device or resource busy")
        requests = cfg.streams or {stream.color: (640, 480, format.rgb8, 30)}
        both_on_usb2 = camera.usb.startswith("2") and len(requests) > 1
        if both_on_usb2 or not all(camera.supports_profile(k, *r) for k, r in requests.items()):
            raise RuntimeError("Couldn't resolve requests")
        profiles = {k: video_stream_profile(k, r[2], r[0], r[1], r[3], camera) for k, r in requests.items()}
        camera.streaming = True
        self._camera, self._stop = camera, threading.Event()
        self._profile = pipeline_profile(camera, profiles)
        self._thread = threading.Thread(
            target=self._stream,
            args=(camera, profiles, sink, self._stop),
            name=f"fake-rs-{camera.serial}",
            daemon=True,
        )
        self._thread.start()
        return self._profile

    def stop(self) -> None:
        if self._thread is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        assert self._camera is not None
        self._camera.streaming = False
        if not self._camera.connected:
            raise RuntimeError("failed to stop streaming: No such device")

    def get_active_profile(self) -> pipeline_profile:
        if self._profile is None:
            raise RuntimeError(
                "get_active_profile() can only be called between a start() and a following stop()"
            )
        return self._profile

    def _stream(
        self,
        camera: FakeCamera,
        profiles: dict[stream, video_stream_profile],
        sink: Callable[[frame], None],
        stop: threading.Event,
    ) -> None:
        color = profiles[stream.color]
        period = 1.0 / color.fps()
        t0 = time.monotonic()
        k = 0
        generation = camera.generation
        while not stop.is_set():
            k += 1
            capture = t0 + k * period
            if stop.wait(max(0.0, capture + camera.latency_ms / 1000.0 - time.monotonic())):
                return
            if camera.generation != generation:
                return  # unplugged: this stream sends nothing more
            number, delivered = camera.next_frame()
            wall_capture_ns = time.time_ns() - round((time.monotonic() - capture) * 1e9)
            camera.capture_wall_ns[number] = wall_capture_ns
            if delivered:
                sink(self._frames(camera, profiles, number, capture, wall_capture_ns))

    def _frames(
        self,
        camera: FakeCamera,
        profiles: dict[stream, video_stream_profile],
        number: int,
        capture_monotonic: float,
        wall_capture_ns: int,
    ) -> frame:
        domain = camera.domain()
        timestamp = {
            timestamp_domain.global_time: wall_capture_ns / 1e6,
            timestamp_domain.hardware_clock: camera.hardware_ms(capture_monotonic),
            timestamp_domain.system_time: time.time_ns() / 1e6,
        }[domain]
        metadata = (
            {
                frame_metadata_value.frame_counter: number,
                frame_metadata_value.time_of_arrival: time.time_ns() // 10**6,
            }
            if camera.metadata
            else {}
        )
        color = profiles[stream.color]
        w, h = color.width(), color.height()
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[:] = _COLOUR_RGB if color.format() == format.rgb8 else _COLOUR_RGB[::-1]
        frames: list[frame] = [
            video_frame(color, rgb, number=number, timestamp_ms=timestamp, domain=domain, metadata=metadata)
        ]
        if stream.depth not in profiles:
            return frames[0]  # a single stream comes as a bare frame, not a frameset
        d = profiles[stream.depth]
        true_mm = depth_mm(d.width(), d.height())
        aligned = np.rint(true_mm * (0.001 / camera.depth_scale)).astype(np.uint16)  # in depth units
        unaligned = np.zeros_like(aligned)
        unaligned[:, _BASELINE_PX:] = aligned[:, :-_BASELINE_PX]
        frames.append(
            depth_frame(
                d,
                unaligned,
                aligned=aligned,
                number=number,
                timestamp_ms=timestamp,
                domain=domain,
                metadata=metadata,
            )
        )
        return composite_frame(frames)
