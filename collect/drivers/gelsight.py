"""The GelSight Mini tactile sensor: a UVC camera read through OpenCV's V4L2 backend.

Finding it: a Mini exposes two V4L2 nodes (the capture node and a metadata node) whose /dev/videoN numbers
change with plug order, so it is opened by its udev name in /dev/v4l/by-id, e.g.
`usb-Arducam_Technology_Co.__Ltd._GelSight_Mini_R0B_2BNN-4ZE7_2BNN4ZE7-video-index0`: the name carries the
serial number and only the `-video-index0` node delivers images. `device` in the config is any part of that
name (spaces match udev's underscores), or the full path.

Streaming: the R0B firmware offers one mode, MJPEG 3280x2464 at 25 fps (it accepts a smaller size and keeps
this one). Decoding 8 MP per frame costs a core, which alone can pull the rate down to the 15-18 fps users report
on Linux, so the driver takes the raw JPEG bytes from the driver (CAP_PROP_CONVERT_RGB off) and decodes them at
the reduced scale libjpeg offers (1/2, 1/4 or 1/8: the largest that still covers the output after the crop).
Each frame is then turned into the standard preprocessed image: the border cropped (`crop` of each side: the
housing and the gel's edge), resized to `width` x `height`, RGB. One thread reads the capture (OpenCV captures are
not thread-safe) and owns it; `read()` hands out its frames.

Timing: OpenCV's CAP_PROP_POS_MSEC is not a dependable capture time on V4L2 (0 before the first grab, and its
clock and reference point vary with the OpenCV version and the UVC driver), and the Mini has no device clock to
map. So the capture time is the host receive time minus a fixed latency estimate (`latency_ms`): the recorded
latency is that constant, and the interval jitter is the host's receive jitter. Frame counter: the sensor has
none that OpenCV exposes, so `seq` counts frames, and a gap longer than 2.5 frame periods (the measured period,
the nominal one until there is one) advances it by the frames that should have come meanwhile, so the recorder
counts them as drops. A gap can also be the host falling behind while the kernel queued frames: those then come
back to back, are stamped a period apart from the last frame before the gap and are not counted as lost (only
what the kernel's buffers could not hold is). The real rate is measured over a rolling window
(`measured_rate_hz`); the stream announces the configured nominal `rate_hz`, and when the two differ by more
than 15% the driver says so in `notes()`.

Exposure and white balance are switched to manual (locked at the values auto exposure settled on, or at the
configured ones) and read back: lighting drift would otherwise show up as false marker flow.
"""

from __future__ import annotations

import contextlib
import os
import re
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from collect.clock import now_ns
from collect.devices import DeviceError, Frame, Role, Stamp, StreamInfo
from collect.drivers import Found

if TYPE_CHECKING:
    from collect.config import BuildContext

BY_ID_DIR = "/dev/v4l/by-id"
CAPTURE_SUFFIX = "-video-index0"  # the node that delivers images; -video-index1 is UVC metadata
DROP_GAP_PERIODS = 2.5  # a receive gap longer than this many frame periods counts the missing frames as drops
BURST_PERIODS = 0.5  # frames this close after such a gap were queued by the kernel, not lost
RATE_WINDOW_S = 5.0  # the measured rate is taken over the last this many seconds of frames
RATE_NOTE_FRACTION = 0.15  # measured rate this far from nominal (either way) becomes a note for the operator
READ_FAILURES_FATAL = 3  # consecutive failed cap.read() calls (node still present) that end the stream
RECONNECT_EVERY_S = 1.0  # after an unplug, read() looks for the sensor again at most this often
FIRST_FRAME_TIMEOUT_S = 5.0  # open() fails when the first frame takes longer than this
V4L2_EXPOSURE_MANUAL = 1  # V4L2_CID_EXPOSURE_AUTO menu: 1 = manual, 3 = aperture priority (auto)
_QUEUE = 8  # frames kept for a slow reader; older ones are dropped (a seq gap the recorder sees)
_HELP = (
    "check the sensor's USB cable and port (plug it straight into the PC, not through an unpowered hub), "
    "run `vtam doctor`, and check that this user may open /dev/video* (the `video` group)"
)


@dataclass(frozen=True)
class GelSightMiniConfig:
    """A GelSight Mini found by its /dev/v4l/by-id name, streaming preprocessed 320x240 RGB tactile images."""

    type: ClassVar[str] = "gelsight-mini"
    # part of the /dev/v4l/by-id name (e.g. the serial "2BNN4ZE7"; spaces match udev's "_"), or the full path
    device: str = "GelSight Mini"
    crop: float = 0.15  # fraction of the image cropped from each side (older GelSight code used 1/7)
    width: int = 320  # output pixels after crop and resize
    height: int = 240
    rate_hz: float = 25.0  # nominal rate announced to the recorder; the real one is measured, never assumed
    # 0: lock at the value auto exposure settled on; > 0: lock at this (V4L2 units of 100 us); < 0: leave auto
    exposure: float = 0.0
    white_balance: float = 0.0  # 0: lock at the settled colour temperature; > 0: at this (K); < 0: auto
    settle_s: float = 1.0  # auto exposure settles this long after opening, then is locked
    latency_ms: float = 60.0  # estimated capture-to-receive latency (exposure, readout, USB): not measured
    fourcc: str = "MJPG"  # pixel format to request ("" keeps the driver's)
    capture_width: int = 0  # sensor mode to request; 0 keeps the camera's (R0B firmware: only 3280x2464)
    capture_height: int = 0
    fast_decode: bool = True  # decode the MJPEG bytes at reduced scale (libjpeg DCT scaling), ~10x cheaper
    by_id_dir: str = BY_ID_DIR  # where udev's by-id links live (tests point it at a folder of their own)

    def __post_init__(self) -> None:
        from collect.config import ConfigError

        where = f"{self.type}"
        if not self.device.strip():
            raise ConfigError(
                f"{where}.device is empty: give part of its /dev/v4l/by-id name, e.g. 'GelSight Mini'"
            )
        if not 0.0 <= self.crop < 0.4:
            raise ConfigError(f"{where}.crop = {self.crop}: must be in [0, 0.4); the standard border is 0.15")
        if self.width < 64 or self.height < 48:
            raise ConfigError(
                f"{where}: {self.width}x{self.height} is too small; use at least 64x48 (the standard is 320x240)"
            )
        if not 0.0 < self.rate_hz <= 120.0:
            raise ConfigError(
                f"{where}.rate_hz = {self.rate_hz}: must be in (0, 120]; the Mini runs at about 25"
            )
        if not 0.0 <= self.settle_s <= 10.0:
            raise ConfigError(f"{where}.settle_s = {self.settle_s}: must be between 0 and 10 seconds")
        if not 0.0 <= self.latency_ms <= 1000.0:
            raise ConfigError(f"{where}.latency_ms = {self.latency_ms}: must be between 0 and 1000")
        if self.fourcc and len(self.fourcc) != 4:
            raise ConfigError(
                f"{where}.fourcc = {self.fourcc!r}: four characters like 'MJPG', or '' to keep it"
            )
        size = (self.capture_width, self.capture_height)
        if min(size) < 0 or (size[0] > 0) != (size[1] > 0):
            raise ConfigError(
                f"{where}: set capture_width and capture_height together (both 0 keeps the camera's mode)"
            )
        if not self.by_id_dir.strip():
            raise ConfigError(f"{where}.by_id_dir is empty; the default is {BY_ID_DIR}")

    def build(self, role: Role, ctx: BuildContext) -> GelSightMini:
        return GelSightMini(role, self)


# ---- finding the sensor -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ByIdNode:
    """One /dev/v4l/by-id entry."""

    name: str  # the by-id name, e.g. usb-..._GelSight_Mini_R0B_2BNN-4ZE7_2BNN4ZE7-video-index0
    path: str  # <by-id dir>/<name>
    node: str  # the /dev/videoN it points to

    @property
    def serial(self) -> str:
        """The USB serial number udev put at the end of the name ("" when the name has none)."""
        stem = re.sub(r"-video-index\d+$", "", self.name)
        return stem.rsplit("_", 1)[-1] if "_" in stem else ""


def _norm(text: str) -> str:
    return re.sub(r"[\s_]+", "_", text).lower()  # udev writes spaces as underscores


def by_id_entries(by_id_dir: str = BY_ID_DIR) -> list[ByIdNode]:
    """Every V4L2 by-id entry (any camera), sorted; empty when the folder does not exist."""
    folder = Path(by_id_dir)
    if not folder.is_dir():
        return []
    return [
        ByIdNode(p.name, str(p), os.path.realpath(p)) for p in sorted(folder.iterdir(), key=lambda p: p.name)
    ]


def _listing(entries: list[ByIdNode], by_id_dir: str) -> str:
    if not entries:
        return f"{by_id_dir} lists no V4L2 camera at all"
    return f"the names in {by_id_dir} are: {', '.join(e.name for e in entries)}"


def find_capture_node(device: str, *, by_id_dir: str = BY_ID_DIR, who: str = "GelSight Mini") -> ByIdNode:
    """The capture node (-video-index0) of the one sensor `device` names; DeviceError says why not."""
    entries = by_id_entries(by_id_dir)
    if device.startswith("/"):
        path = Path(device)
        if not os.path.lexists(path):
            raise DeviceError(f"{who}: {device} does not exist ({_listing(entries, by_id_dir)}); {_HELP}")
        if re.search(r"-video-index[1-9]\d*$", path.name):
            raise DeviceError(
                f"{who}: {device} is the sensor's metadata node, it delivers no images; "
                f"use the name ending in {CAPTURE_SUFFIX} beside it"
            )
        return ByIdNode(path.name, str(path), os.path.realpath(path))
    wanted = _norm(device)
    matches = [e for e in entries if wanted in _norm(e.name)]
    capture = [e for e in matches if e.name.endswith(CAPTURE_SUFFIX)]
    if not capture:
        why = (
            f"only non-capture nodes match ({', '.join(e.name for e in matches)})"
            if matches
            else f"no by-id name contains {device!r}"
        )
        raise DeviceError(f"{who}: not found: {why}; {_listing(entries, by_id_dir)}; {_HELP}")
    if len(capture) > 1:
        hint = capture[0].serial or capture[0].name
        raise DeviceError(
            f"{who}: {len(capture)} sensors match device = {device!r}: {', '.join(e.name for e in capture)}; "
            f'name one in the rig config by its serial, e.g. device = "{hint}", or by its full by-id path'
        )
    return capture[0]


def _probe_node(node: str) -> None:
    """Open and close the V4L2 node as OpenCV will; raises OSError (PermissionError without the video group)."""
    fd = os.open(node, os.O_RDWR | os.O_NONBLOCK)
    os.close(fd)


def _permission_message(who: str, entry: ByIdNode) -> str:
    user = os.environ.get("USER") or "this user"
    return (
        f"{who}: permission denied opening {entry.node} ({entry.path}): add the user to the video group "
        f"(`sudo usermod -aG video {user}`, then log out and in) or install a udev rule giving it access"
    )


def discover(by_id_dir: str = BY_ID_DIR) -> list[Found]:
    """The GelSight sensors under /dev/v4l/by-id, one per capture node, with what stops this user using them."""
    found: list[Found] = []
    entries = [e for e in by_id_entries(by_id_dir) if "gelsight" in _norm(e.name)]
    stems = {re.sub(r"-video-index\d+$", "", e.name) for e in entries}
    for stem in sorted(stems):
        group = [e for e in entries if e.name.startswith(stem)]
        capture = next((e for e in group if e.name.endswith(CAPTURE_SUFFIX)), None)
        entry = capture or group[0]
        details = {"by_id": entry.path, "node": entry.node, "serial": entry.serial}
        problems: list[str] = []
        if capture is None:
            problems.append(
                f"only {', '.join(e.name for e in group)} present, no {CAPTURE_SUFFIX} capture node: replug the sensor"
            )
        try:
            _probe_node(entry.node)
            details["readable"] = "yes"
        except PermissionError:
            details["readable"] = "no"
            problems.append(_permission_message("GelSight Mini", entry))
        except OSError as e:
            details["readable"] = "no"
            problems.append(
                f"cannot open {entry.node}: {e.strerror or e}; replug the sensor and run `vtam doctor`"
            )
        found.append(Found("tactile", "GelSight Mini", entry.name, details, problems))
    return found


# ---- frames -------------------------------------------------------------------------------------------------
def _cv2() -> Any:
    try:
        import cv2
    except ImportError as e:
        raise DeviceError(
            "GelSight Mini: OpenCV (cv2) is not installed; install opencv-python-headless (`./studio` does)"
        ) from e
    return cv2


def _open_capture(path: str) -> Any:
    """cv2.VideoCapture on the V4L2 backend (tests replace this with a fake of the same API)."""
    cv2 = _cv2()
    return cv2.VideoCapture(path, cv2.CAP_V4L2)


def preprocess(bgr: np.ndarray, *, crop: float, width: int, height: int) -> np.ndarray:
    """The standard GelSight image: `crop` of each side cut, resized to width x height, BGR -> RGB uint8."""
    cv2 = _cv2()
    h, w = bgr.shape[:2]
    by, bx = int(h * crop), int(w * crop)
    inner = bgr[by : h - by, bx : w - bx]
    small = cv2.resize(inner, (width, height), interpolation=cv2.INTER_AREA)
    return np.asarray(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))


def decode_reduction(width: int, height: int, *, crop: float, out_width: int, out_height: int) -> int:
    """The largest JPEG decode reduction (1, 2, 4 or 8) whose cropped image still covers the output size."""
    for r in (8, 4, 2):
        if width / r * (1 - 2 * crop) >= out_width and height / r * (1 - 2 * crop) >= out_height:
            return r
    return 1


def _fourcc_text(value: float) -> str:
    code = int(value)
    if code <= 0:
        return ""
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))


class GelSightMini:
    """The TactileSensor driver (see the module docstring). `ident` is the by-id name once opened."""

    def __init__(self, role: Role, config: GelSightMiniConfig) -> None:
        self.role = role
        self.config = config
        self.name = f"GelSight Mini {role}"
        self.ident = config.device  # the by-id name once found: it carries the serial number
        self.entry: ByIdNode | None = None
        self._cond = threading.Condition()
        self._frames: deque[Frame] = deque(maxlen=_QUEUE)
        self._error: DeviceError | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._open = False
        self._seq = 0
        self._last_receive: int | None = None
        self._last_capture = 0
        self._captures: deque[int] = deque()  # capture times over the last RATE_WINDOW_S
        self._intervals: deque[int] = deque(maxlen=50)
        self._notes: dict[str, str] = {}
        self._settings: dict[str, str] = {}
        self._decode_flag = 0  # cv2.IMREAD_* flag for raw MJPEG bytes, 0 when OpenCV decodes
        self._bad_frames = 0
        self.unread = 0  # frames dropped because nobody read them in time (the oldest of a full queue)
        self._reconnects = 0
        self._last_reconnect = 0.0

    # ---- Device ---------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        c = self.config
        return [StreamInfo(self.role, "tactile", c.rate_hz, width=c.width, height=c.height)]

    @property
    def who(self) -> str:
        """The device as the operator knows it, for messages."""
        where = f" at {self.entry.path}" if self.entry is not None else f" ({self.config.device!r})"
        return f"{self.role} GelSight Mini{where}"

    def open(self) -> None:
        if self._open:
            return
        self._stop.clear()
        with self._cond:
            self._frames.clear()
        self._start(warm_up_s=self.config.settle_s, first_frame_s=FIRST_FRAME_TIMEOUT_S)
        self._open = True

    def close(self) -> None:
        self._open = False
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            # a V4L2 read returns within a frame period; the thread then releases the capture itself
            self._thread.join(timeout=2.0)
            self._thread = None

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next preprocessed frame; DeviceError after `timeout_s` without one or once the sensor is gone."""
        if not self._open:
            raise DeviceError(f"{self.who} is not open; open the rig before reading it")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._frames and self._error is None and self._open:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceError(
                        f"{self.who}: no frame for {timeout_s:.1f} s; the sensor stalled: {_HELP}, and that no "
                        "other program (the app, vtam record, a camera viewer) is reading it"
                    )
                self._cond.wait(left)
            if self._frames:
                return self._frames.popleft()
            error = self._error
        if error is None:
            raise DeviceError(f"{self.who} was closed")
        if self._reconnect():
            return self.read(max(0.05, deadline - time.monotonic()))
        raise error

    # ---- what the operator should know ---------------------------------------------------------------------
    @property
    def measured_rate_hz(self) -> float | None:
        """Frames per second the sensor delivered over the last RATE_WINDOW_S; None before two frames."""
        with self._cond:
            if len(self._captures) < 2 or self._captures[-1] == self._captures[0]:
                return None
            return (len(self._captures) - 1) / ((self._captures[-1] - self._captures[0]) / 1e9)

    def notes(self) -> list[str]:
        """Plain sentences for the operator: refused settings, a rate far from nominal, reconnections."""
        out = list(dict(self._notes).values())
        rate = self.measured_rate_hz
        with self._cond:
            span_s = (self._captures[-1] - self._captures[0]) / 1e9 if len(self._captures) > 1 else 0.0
        nominal = self.config.rate_hz
        if (
            rate is not None
            and span_s >= 0.6 * RATE_WINDOW_S
            and abs(rate / nominal - 1) > RATE_NOTE_FRACTION
        ):
            out.append(
                f"{self.who}: measured {rate:.1f} fps, nominal {nominal:g} (rate_hz). Some Linux V4L2 setups "
                f"deliver 15-18 fps: if this persists, set rate_hz = {rate:.0f} in the rig config so the "
                "episodes' rate checks match the sensor; else give it a USB port of its own and check the CPU load"
            )
        if self._bad_frames:
            out.append(f"{self.who}: {self._bad_frames} corrupt MJPEG frame(s) skipped; check the USB cable")
        if self._reconnects:
            out.append(
                f"{self.who}: unplugged and reconnected {self._reconnects} time(s); the episodes recorded then "
                "have a tactile gap"
            )
        return out

    def settings(self) -> dict[str, str]:
        """What the sensor accepted (format, mode, decode, exposure, white balance) and its measured rate."""
        out = dict(self._settings)
        rate = self.measured_rate_hz
        if rate is not None:
            out["measured_rate"] = f"{rate:.1f} fps (nominal {self.config.rate_hz:g})"
        return out

    # ---- opening ----------------------------------------------------------------------------------------------
    def _start(self, *, warm_up_s: float, first_frame_s: float) -> None:
        """Find, open and configure the sensor, let auto exposure settle, lock it, start the reading thread."""
        c = self.config
        entry = find_capture_node(c.device, by_id_dir=c.by_id_dir, who=f"{self.role} GelSight Mini")
        self.entry, self.ident = entry, entry.name
        try:
            _probe_node(entry.node)
        except PermissionError as e:
            raise DeviceError(_permission_message(self.who, entry)) from e
        except OSError as e:
            raise DeviceError(f"{self.who}: cannot open {entry.node}: {e.strerror or e}; {_HELP}") from e
        cap = _open_capture(entry.path)
        try:
            if not cap.isOpened():
                raise DeviceError(
                    f"{self.who}: OpenCV's V4L2 backend could not open {entry.node}; is another program using "
                    f"the sensor (the app, vtam record, a camera viewer)? {_HELP}"
                )
            self._configure(cap)
            self._warm_up(cap, warm_up_s, first_frame_s)
            self._lock_controls(cap)
        except BaseException:
            cap.release()
            raise
        with self._cond:
            self._error = None
        self._thread = threading.Thread(
            target=self._run, args=(cap,), name=f"gelsight-{self.role}", daemon=True
        )
        self._thread.start()

    def _configure(self, cap: Any) -> None:
        cv2 = _cv2()
        c = self.config
        if c.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*c.fourcc))
        fourcc = _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
        self._settings["format"] = fourcc or "unknown"
        if c.fourcc and fourcc != c.fourcc:
            self._notes["format"] = (
                f"{self.who}: asked for {c.fourcc} frames, the driver kept {fourcc or 'its own'}"
            )
        if c.capture_width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.capture_width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.capture_height)
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._settings["mode"] = f"{width}x{height}"
        if c.capture_width and (width, height) != (c.capture_width, c.capture_height):
            self._notes["mode"] = (
                f"{self.who}: asked for {c.capture_width}x{c.capture_height}, the sensor streams {width}x{height} "
                "(its firmware has no other mode); set capture_width = capture_height = 0"
            )
        self._decode_flag = 0
        raw = c.fast_decode and fourcc in ("MJPG", "JPEG") and cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        if raw and cap.get(cv2.CAP_PROP_CONVERT_RGB) == 0:  # read() now returns the JPEG bytes
            r = decode_reduction(width, height, crop=c.crop, out_width=c.width, out_height=c.height)
            self._decode_flag = {
                1: cv2.IMREAD_COLOR,
                2: cv2.IMREAD_REDUCED_COLOR_2,
                4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8,
            }[r]
            self._settings["decode"] = f"MJPEG decoded by the driver at 1/{r} scale"
        else:
            self._settings["decode"] = "decoded by OpenCV"

    def _warm_up(self, cap: Any, warm_up_s: float, first_frame_s: float) -> None:
        """Read (and drop) frames while auto exposure settles; the first one must come within first_frame_s."""
        start = time.monotonic()
        got = 0
        last: int | None = None
        sample: np.ndarray | None = None
        while True:
            ok, frame = cap.read()
            if ok and frame is not None:
                got, sample = got + 1, frame
                receive = now_ns()
                if last is not None:
                    self._intervals.append(receive - last)  # the sensor's real period, from the start
                last = receive
            elif not os.path.exists(self.entry.path if self.entry else ""):
                raise DeviceError(f"{self.who}: the sensor disappeared while opening; {_HELP}")
            elapsed = time.monotonic() - start
            if sample is not None and elapsed >= warm_up_s:
                self._check_decodes(cap, sample)
                return
            if not got and elapsed >= first_frame_s:
                raise DeviceError(
                    f"{self.who}: opened, but no frame came in {first_frame_s:.1f} s; is another program reading "
                    f"it (the app, vtam record, a camera viewer)? {_HELP}"
                )
            if not ok:
                time.sleep(0.02)

    def _check_decodes(self, cap: Any, sample: np.ndarray) -> None:
        """Raw frames that are not JPEG (a driver that ignored the format): let OpenCV convert them instead."""
        try:
            self._preprocess(sample)
        except ValueError as e:
            if not self._decode_flag:
                raise DeviceError(f"{self.who}: its frames cannot be decoded ({e}); {_HELP}") from e
            cv2 = _cv2()
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 1)
            self._decode_flag = 0
            self._settings["decode"] = "decoded by OpenCV (the raw frames were not JPEG)"

    def _lock_controls(self, cap: Any) -> None:
        cv2 = _cv2()
        c = self.config
        if c.exposure < 0:
            self._settings["exposure"] = "auto (exposure < 0 in the rig config)"
            self._notes.pop("exposure", None)
        else:
            settled = cap.get(cv2.CAP_PROP_EXPOSURE)
            value = c.exposure if c.exposure > 0 else settled
            problem = self._lock(
                cap,
                cv2.CAP_PROP_AUTO_EXPOSURE,
                V4L2_EXPOSURE_MANUAL,
                cv2.CAP_PROP_EXPOSURE,
                value,
                "exposure",
            )
            self._report(problem, "exposure", "lighting drift will show up as false flow")
        if c.white_balance < 0:
            self._settings["white_balance"] = "auto (white_balance < 0 in the rig config)"
            self._notes.pop("white_balance", None)
        else:
            settled = cap.get(cv2.CAP_PROP_WB_TEMPERATURE)
            value = c.white_balance if c.white_balance > 0 else settled
            problem = self._lock(
                cap, cv2.CAP_PROP_AUTO_WB, 0, cv2.CAP_PROP_WB_TEMPERATURE, value, "white_balance", unit=" K"
            )
            self._report(problem, "white balance", "colour drift will show up as false flow")

    def _lock(
        self,
        cap: Any,
        mode_prop: int,
        manual: int,
        value_prop: int,
        value: float,
        key: str,
        *,
        unit: str = "",
    ) -> str:
        """Switch one control to manual at `value` and read both back; returns what went wrong ("" if locked)."""
        if not cap.set(mode_prop, manual):
            return "the driver refused manual mode"
        mode = cap.get(mode_prop)
        if mode != manual:
            return f"the driver accepted manual mode but reports mode {mode:g}"
        if value <= 0:  # the settled value cannot be read: manual mode keeps the current one
            self._settings[key] = "locked at the camera's current value"
            return ""
        if not cap.set(value_prop, value):
            return f"the driver refused the value {value:g}{unit}"
        got = cap.get(value_prop)
        if got <= 0:
            return f"the driver accepted {value:g}{unit} but cannot read it back"
        clamped = (
            f" (asked {value:g}, the driver clamped it)" if abs(got - value) > max(1.0, 0.01 * value) else ""
        )
        self._settings[key] = f"locked at {got:g}{unit}{clamped}"
        return ""

    def _report(self, problem: str, what: str, consequence: str) -> None:
        key = what.replace(" ", "_")
        if problem:
            self._settings[key] = f"not locked: {problem}"
            self._notes[key] = (
                f"{self.who}: {what} could not be locked ({problem}): {consequence}; check "
                f"`v4l2-ctl -d {self.entry.node if self.entry else '/dev/videoN'} --list-ctrls`"
            )
        else:
            self._notes.pop(key, None)

    # ---- the reading thread ------------------------------------------------------------------------------------
    def _run(self, cap: Any) -> None:
        failures = 0
        skipped = 0  # frames lost after a burst, counted on the next fresh frame
        held: list[tuple[np.ndarray, int]] = []  # read back to back after a long gap: the kernel's queue
        try:
            while not self._stop.is_set():
                ok, raw = cap.read()
                receive = now_ns()
                if not ok or raw is None:
                    if held:
                        self._deliver_after_gap(held, receive)
                        held = []
                    failures += 1
                    gone = self.entry is None or not os.path.exists(self.entry.path)
                    if gone or failures >= READ_FAILURES_FATAL:
                        why = "its node disappeared" if gone else f"{failures} reads in a row failed"
                        message = f"{self.who}: the sensor stopped streaming ({why}: unplugged?); {_HELP}"
                        self._fail(DeviceError(message))
                        return
                    time.sleep(0.01)
                    continue
                failures = 0
                period = self._period_ns()
                last = self._last_receive
                if held:
                    if receive - held[-1][1] < BURST_PERIODS * period and len(held) < _QUEUE:
                        held.append((raw, receive))
                        continue
                    skipped = self._deliver_after_gap(held, receive)
                    held = []
                elif last is not None and receive - last > DROP_GAP_PERIODS * period:
                    held = [(raw, receive)]  # the next read tells a sensor drop from a host stall
                    continue
                elif last is not None:
                    self._intervals.append(receive - last)
                self._deliver(raw, receive, receive - self._latency_ns, skipped=skipped)
                skipped = 0
        except Exception as e:  # an OpenCV error must end the stream with a message, never silently
            self._fail(DeviceError(f"{self.who}: reading failed: {e!r}; {_HELP}"))
        finally:
            cap.release()

    @property
    def _latency_ns(self) -> int:
        return int(self.config.latency_ms * 1e6)

    def _deliver_after_gap(self, held: list[tuple[np.ndarray, int]], next_receive: int) -> int:
        """Deliver the frames read after a gap longer than DROP_GAP_PERIODS; returns the frames lost after them.

        One frame, then the normal rhythm: the sensor lost frames before it (its seq skips them). Several at once:
        the host fell behind and the kernel queued frames meanwhile; uvcvideo keeps the oldest ones (new frames
        find no free buffer), so they were captured a period apart after the last delivered frame and are stamped
        so, and whatever else the gap held was lost after them.
        """
        period = self._period_ns()
        assert self._last_receive is not None
        if len(held) == 1:
            raw, receive = held[0]
            lost = max(0, round((receive - self._last_receive) / period) - 1)
            self._deliver(raw, receive, receive - self._latency_ns, skipped=lost)
            return 0
        slots = round((next_receive - self._last_receive) / period)  # frames due since the last one delivered
        lost = max(0, slots - len(held) - 1)
        base = self._last_capture
        for i, (raw, receive) in enumerate(held, 1):
            self._deliver(raw, receive, min(receive - self._latency_ns, base + round(i * period)))
        return lost

    def _preprocess(self, raw: np.ndarray) -> np.ndarray:
        cv2 = _cv2()
        c = self.config
        bgr = raw
        if raw.ndim != 3:  # raw MJPEG bytes (CONVERT_RGB off)
            decoded = cv2.imdecode(raw.reshape(-1), self._decode_flag or cv2.IMREAD_COLOR)
            if decoded is None:
                raise ValueError("corrupt MJPEG frame")
            bgr = decoded
        elif raw.shape[2] != 3:
            raise ValueError(f"a {raw.shape} frame is not a colour image")
        return preprocess(bgr, crop=c.crop, width=c.width, height=c.height)

    def _deliver(self, raw: np.ndarray, receive: int, capture: int, *, skipped: int = 0) -> None:
        """Preprocess one frame and queue it for read(); `skipped` frames were lost just before it."""
        try:
            rgb = self._preprocess(raw)
        except ValueError:  # a corrupt MJPEG frame counts as a lost one
            self._bad_frames += 1
            rgb = None
        with self._cond:
            self._seq += 1 + skipped
            self._last_receive, self._last_capture = receive, capture
            if rgb is None:
                return
            self._captures.append(capture)
            while self._captures and self._captures[0] < capture - int(RATE_WINDOW_S * 1e9):
                self._captures.popleft()
            if len(self._frames) == self._frames.maxlen:
                self.unread += 1  # the reader fell behind: its next frame shows the gap in seq
            self._frames.append(Frame(Stamp(capture_ns=capture, receive_ns=receive, seq=self._seq), rgb))
            self._cond.notify_all()

    def _period_ns(self) -> float:
        """The sensor's frame period: the median recent interval once there are enough, else the nominal one."""
        if len(self._intervals) >= 5:
            return float(statistics.median(self._intervals))
        return 1e9 / self.config.rate_hz

    def _fail(self, error: DeviceError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def _reconnect(self) -> bool:
        """After an unplug: open the sensor again if it is back (at most once a second)."""
        if not self._open or time.monotonic() - self._last_reconnect < RECONNECT_EVERY_S:
            return False
        self._last_reconnect = time.monotonic()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with contextlib.suppress(DeviceError):
            self._start(warm_up_s=0.0, first_frame_s=1.0)
            self._reconnects += 1
            return True
        return False
