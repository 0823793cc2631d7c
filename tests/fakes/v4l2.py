"""A fake of what a GelSight Mini looks like through Linux V4L2 and OpenCV's `cv2.VideoCapture(path, CAP_V4L2)`.

- `FakeCamera`: the sensor itself: one MJPEG mode (the R0B firmware's only one, scaled down here so tests stay
  cheap), its own frame schedule at `rate_hz` whoever reads it, UVC controls with the V4L2 driver's rules (the
  exposure_auto menu takes 1 = manual or 3 = aperture priority; an absolute exposure or colour temperature is
  refused while its auto mode is on; values are clamped to the control's range), and what goes wrong on a rig:
  frames the device loses, stalls, reads that fail, unplugging (the nodes vanish) and replugging (controls back
  to their power-on defaults).
- `FakeVideoCapture`: `cv2.VideoCapture`'s API over a camera: `isOpened`, `read` (blocks until the next frame;
  BGR, or the raw 1xN JPEG bytes when CAP_PROP_CONVERT_RGB is off; `(False, None)` once unplugged), `set`/`get`
  (False / -1.0 for controls the device lacks; width/height requests are accepted and ignored, as the Mini does),
  `release`.
- `FakeV4L2`: a /dev/v4l/by-id folder in a temp dir with udev's names (two nodes per sensor: -video-index0 for
  capture, -video-index1 for metadata), symlinks to stand-in /dev/videoN files, and the two OS seams of the driver:
  `open_capture` (for `gelsight._open_capture`) and `probe` (the kernel's permission check on a node, for
  `gelsight._probe_node`: tests run as root, so file modes cannot deny access).

Frames are rendered by the simulator's GelSight renderer (lit gel, 7x9 markers) into the centre of a dark
housing border that the driver's standard 15% crop removes exactly.
"""

from __future__ import annotations

import errno
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from collect.sim.state import TactileContact
from collect.sim.tactile import GelSightRenderer

HOUSING_BGR = (24, 24, 24)
_VARIANTS = 6  # distinct noisy renders cycled per contact state (real sensors never repeat a frame)
BUFFERS = 4  # V4L2 buffers OpenCV requests (its default)


def _fourcc(text: str) -> int:
    return int(cv2.VideoWriter.fourcc(*text))


@dataclass
class Control:
    value: float
    low: float
    high: float


@dataclass
class FakeCamera:
    """One GelSight Mini. Events are keyed by the number of frames delivered so far."""

    serial: str = "2BNN4ZE7"
    width: int = 1280  # the one streaming mode (the real R0B: 3280x2464)
    height: int = 960
    rate_hz: float = 25.0  # what the sensor really delivers
    crop: float = 0.15  # the housing border drawn around the gel, as a fraction of each side
    settled_exposure: float = 156.0  # what auto exposure settles on (V4L2 units of 100 us)
    settled_wb: float = 4600.0  # K
    missing: set[int] = field(default_factory=set)  # CAP_PROP_* the device lacks: set False, get -1
    ignores: set[int] = field(default_factory=set)  # CAP_PROP_* set() accepts but the device never applies
    drop_at: dict[int, int] = field(default_factory=dict)  # after n delivered frames, k frames are lost
    stall_at: dict[int, float] = field(
        default_factory=dict
    )  # after n delivered frames: nothing for s seconds
    # after n delivered frames, the reading process is away for s seconds (descheduled) while the sensor streams
    host_stall_at: dict[int, float] = field(default_factory=dict)
    fail_reads_at: int | None = None  # after n delivered frames, every read fails (node still present)
    unplug_at: int | None = None  # after n delivered frames, the sensor is unplugged
    contact: TactileContact | None = None  # what presses the gel (None: nothing)
    seed: int = 0

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        self.plugged = True
        self.generation = 0  # bumped at every plug: a capture opened before an unplug stays dead
        self.on_unplug: Callable[[FakeCamera], None] | None = None
        self.busy = False  # another process streams it: opening works, streaming does not
        self.delivered = 0
        self.lost = 0  # frames the sensor captured that no read returned
        self.renderer = GelSightRenderer(320, 240, seed=self.seed)
        self._rng = np.random.default_rng(self.seed + 1)
        self._cache: dict[tuple[TactileContact | None, int], tuple[np.ndarray, np.ndarray]] = {}
        self.power_on()

    @property
    def model(self) -> str:
        dashed = f"{self.serial[:4]}-{self.serial[4:]}"
        return f"GelSight Mini R0B {dashed}"

    def power_on(self) -> None:
        """Controls back to the firmware's defaults: auto exposure and auto white balance."""
        self.formats = {"MJPG": _fourcc("MJPG")}
        self.fourcc = _fourcc("MJPG")
        self.controls: dict[int, Control] = {
            cv2.CAP_PROP_AUTO_EXPOSURE: Control(3, 1, 3),
            cv2.CAP_PROP_EXPOSURE: Control(self.settled_exposure, 1, 10000),
            cv2.CAP_PROP_AUTO_WB: Control(1, 0, 1),
            cv2.CAP_PROP_WB_TEMPERATURE: Control(self.settled_wb, 2800, 6500),
        }

    # ---- images -----------------------------------------------------------------------------------------------
    def gel_rgb(self, variant: int = 0) -> np.ndarray:
        """The 320x240 RGB gel image the camera's centre shows (what the driver's output should equal)."""
        return self._images(variant)[0]

    def jpeg(self, variant: int) -> np.ndarray:
        return self._images(variant)[1]

    def _images(self, variant: int) -> tuple[np.ndarray, np.ndarray]:
        key = (self.contact, variant % _VARIANTS)
        if key not in self._cache:
            gel = self.renderer.render(self.contact, self._rng)
            canvas = np.empty((self.height, self.width, 3), np.uint8)
            canvas[:] = HOUSING_BGR
            by, bx = int(self.height * self.crop), int(self.width * self.crop)
            inner = (self.width - 2 * bx, self.height - 2 * by)
            canvas[by : self.height - by, bx : self.width - bx] = cv2.resize(
                cv2.cvtColor(gel, cv2.COLOR_RGB2BGR), inner, interpolation=cv2.INTER_CUBIC
            )
            ok, data = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 92])
            assert ok
            self._cache[key] = (gel, data.reshape(1, -1))
        return self._cache[key]


class FakeVideoCapture:
    """`cv2.VideoCapture(path, cv2.CAP_V4L2)` on one node of the fake tree."""

    def __init__(self, camera: FakeCamera | None, *, capture_node: bool) -> None:
        self.camera = camera
        self._opened = camera is not None and capture_node and camera.plugged
        self._generation = camera.generation if camera is not None else -1
        self.convert_rgb = True
        self._t0: float | None = None
        self._k = 0  # the sensor's index of the last frame handed out
        self._queued: list[int] = []
        self.sets: list[tuple[int, float]] = []  # every set() call, for tests

    def isOpened(self) -> bool:
        return self._opened

    def release(self) -> None:
        self._opened = False

    def read(self) -> tuple[bool, np.ndarray | None]:
        cam = self.camera
        if not self._opened or cam is None or not cam.plugged or cam.generation != self._generation:
            return False, None  # ENODEV: the device behind this file descriptor is gone
        period = 1.0 / cam.rate_hz
        if cam.busy:
            time.sleep(period)  # VIDIOC_STREAMON fails with EBUSY: every read fails
            return False, None
        if self._queued:  # filled while the reader was away: dequeued at once
            return self._frame(self._queued.pop(0))
        n = cam.delivered
        if cam.unplug_at is not None and n >= cam.unplug_at:
            cam.plugged = False
            if cam.on_unplug is not None:
                cam.on_unplug(cam)
            return False, None
        if cam.fail_reads_at is not None and n >= cam.fail_reads_at:
            time.sleep(period)
            return False, None
        if self._t0 is None:
            self._t0 = time.monotonic()
        time.sleep(cam.host_stall_at.pop(n, 0.0))
        self._k += 1 + cam.drop_at.get(n, 0)
        cam.lost += cam.drop_at.get(n, 0)
        self._t0 += cam.stall_at.get(n, 0.0)
        now_k = int((time.monotonic() - self._t0) / period)  # the frame the sensor is capturing now
        if now_k - self._k >= BUFFERS:
            # the reader fell behind and the driver's buffers filled up: they hold the oldest frames, the ones
            # captured after found no free buffer and were lost (uvcvideo); the next fresh one follows them
            self._queued = list(range(self._k + 1, self._k + BUFFERS))
            cam.lost += now_k - (self._k + BUFFERS - 1)
            first, self._k = self._k, now_k
            return self._frame(first)
        time.sleep(max(0.0, self._t0 + self._k * period - time.monotonic()))
        return self._frame(self._k)

    def _frame(self, k: int) -> tuple[bool, np.ndarray]:
        cam = self.camera
        assert cam is not None
        with cam.lock:
            cam.delivered += 1
            data = cam.jpeg(k)
        if not self.convert_rgb:
            return True, data.copy()
        decoded = cv2.imdecode(data.reshape(-1), cv2.IMREAD_COLOR)
        assert decoded is not None
        return True, decoded

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        cam = self.camera
        if cam is None or not self._opened:
            return False
        if prop == cv2.CAP_PROP_CONVERT_RGB:
            self.convert_rgb = bool(value)
            return True
        if prop == cv2.CAP_PROP_FOURCC:
            if int(value) not in cam.formats.values():
                return False  # OpenCV restores the old format and says no
            cam.fourcc = int(value)
            return True
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return True  # accepted; the Mini keeps its one mode
        if prop in cam.missing or prop not in cam.controls:
            return False
        if prop in cam.ignores:
            return True
        control = cam.controls[prop]
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE and round(value) not in (1, 3):
            return False  # not an item of the exposure_auto menu this camera offers
        if prop == cv2.CAP_PROP_EXPOSURE and cam.controls[cv2.CAP_PROP_AUTO_EXPOSURE].value != 1:
            return False  # inactive while auto exposure is on
        if prop == cv2.CAP_PROP_WB_TEMPERATURE and cam.controls[cv2.CAP_PROP_AUTO_WB].value != 0:
            return False  # inactive while auto white balance is on
        control.value = float(min(max(round(value), control.low), control.high))
        return True

    def get(self, prop: int) -> float:
        cam = self.camera
        if cam is None or not self._opened:
            return 0.0
        if prop == cv2.CAP_PROP_CONVERT_RGB:
            return float(self.convert_rgb)
        if prop == cv2.CAP_PROP_FOURCC:
            return float(cam.fourcc)
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(cam.width)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(cam.height)
        if prop == cv2.CAP_PROP_FPS:
            return 25.0  # what the mode claims, whatever the sensor really delivers
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 0.0 if self._t0 is None else 1000.0 * (time.monotonic() % 4096.0)  # not a usable clock
        if prop in cam.missing or prop not in cam.controls:
            return -1.0
        return cam.controls[prop].value


class FakeV4L2:
    """A fake /dev/v4l/by-id tree with plugged-in cameras, and the driver's two OS seams over it."""

    def __init__(self, root: Path) -> None:
        self.by_id = root / "by-id"
        self.dev = root / "dev"
        self.by_id.mkdir(parents=True)
        self.dev.mkdir()
        self.cameras: list[FakeCamera] = []
        self._nodes: dict[str, tuple[FakeCamera, int]] = {}  # /dev/videoN -> camera, by-id index
        self._denied: set[str] = set()
        self._next = 0
        self.captures: list[FakeVideoCapture] = []

    def install(self, monkeypatch: pytest.MonkeyPatch) -> FakeV4L2:
        from collect.drivers import gelsight

        monkeypatch.setattr(gelsight, "_open_capture", self.open_capture)
        monkeypatch.setattr(gelsight, "_probe_node", self.probe)
        return self

    def config(self, **overrides: Any) -> Any:
        from collect.drivers.gelsight import GelSightMiniConfig

        return GelSightMiniConfig(**{"by_id_dir": str(self.by_id), "settle_s": 0.1, **overrides})

    # ---- the tree ---------------------------------------------------------------------------------------------
    def plug(self, camera: FakeCamera | None = None, **kwargs: Any) -> FakeCamera:
        cam = camera or FakeCamera(**kwargs)
        cam.on_unplug = self._remove_links
        if cam not in self.cameras:
            self.cameras.append(cam)
        cam.plugged = True
        cam.generation += 1
        cam.power_on()
        for variant in range(_VARIANTS):  # render now: a first read must not wait for it
            cam.jpeg(variant)
        stem = f"usb-Arducam_Technology_Co.__Ltd._{cam.model.replace(' ', '_')}_{cam.serial}"
        for index in (0, 1):
            node = self.dev / f"video{self._next}"
            self._next += 1
            node.touch()
            self._nodes[str(node)] = (cam, index)
            (self.by_id / f"{stem}-video-index{index}").symlink_to(node)
        return cam

    def add_other(self, name: str) -> None:
        """Another camera's by-id entry (e.g. a RealSense), which the driver must not pick."""
        node = self.dev / f"video{self._next}"
        self._next += 1
        node.touch()
        (self.by_id / name).symlink_to(node)

    def unplug(self, camera: FakeCamera) -> None:
        camera.plugged = False
        self._remove_links(camera)

    def replug(self, camera: FakeCamera) -> None:
        """The same sensor plugged back in (new /dev/videoN numbers, controls reset, no more failures)."""
        camera.unplug_at = camera.fail_reads_at = None
        self.plug(camera)

    def deny(self, camera: FakeCamera) -> None:
        """This user may not open the camera's nodes (not in the video group)."""
        self._denied |= {node for node, (cam, _) in self._nodes.items() if cam is camera}

    def by_id_name(self, camera: FakeCamera, index: int = 0) -> str:
        return next(
            p.name
            for p in self.by_id.iterdir()
            if camera.serial in p.name and p.name.endswith(f"index{index}")
        )

    def _remove_links(self, camera: FakeCamera) -> None:
        for link in list(self.by_id.iterdir()):
            target = str(link.readlink())
            if self._nodes.get(target, (None, 0))[0] is camera:
                link.unlink()
                Path(target).unlink(missing_ok=True)
                del self._nodes[target]

    # ---- the OS seams -----------------------------------------------------------------------------------------
    def probe(self, node: str) -> None:
        if node in self._denied:
            raise PermissionError(errno.EACCES, "Permission denied", node)
        if node not in self._nodes:
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", node)

    def open_capture(self, path: str) -> FakeVideoCapture:
        node = str(Path(path).resolve()) if Path(path).exists() else ""
        camera, index = self._nodes.get(node, (None, 0))
        if node in self._denied:
            camera = None  # OpenCV cannot open it either
        capture = FakeVideoCapture(camera, capture_node=index == 0)
        self.captures.append(capture)
        return capture
