"""Live camera and tactile views for every open tab, at the cameras' rate, without ever lagging behind.

One thread does all the work, never a device thread: each new frame is encoded to JPEG once (the tactile view
with its virtual-force overlay drawn in) and the same bytes go to every tab that is ready for more.

Flow control: Viser queues whatever it is given, and a slow client (a laptop on Wi-Fi, a busy browser) fills
the kernel's socket buffers, so its view falls seconds behind instead of skipping frames. So after sending a
tab its frames, the feed sends a websocket ping and gives that tab nothing new until the pong returns: the
browser answers a ping only after it has read everything sent before it. A tab gets every frame when it keeps
up and the newest frame when it does not, and is never more than about one frame behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import cv2
import numpy as np
import viser

from collect.devices import Frame
from dataset.virtual_force import Estimator

JPEG_QUALITY = 80
LIVE_WIDTH = 480  # px: the live views are shown ~420 px wide; smaller frames decode faster in the browser
PING_TIMEOUT_S = 2.0  # a pong this late: the tab is treated as ready again (it may have missed one)
FORCE_HISTORY_S = 10.0


@dataclass
class _Tab:
    client: viser.ClientHandle
    images: dict[str, viser.GuiImageHandle]
    pending: Future[float] | None = None
    sent_at: float = 0.0
    sent_seq: dict[str, int] = field(default_factory=dict)
    delivered: dict[str, deque[float]] = field(default_factory=dict)  # monotonic times frames were sent
    rtt_ms: float | None = None


class ForceTracker:
    """The tactile stream's virtual force, live: the same estimator the converter uses, against the recording
    set's stored no-contact reference (the one its episodes carry, see `use_reference`), else against a live
    frame: the first one, or the one when the operator re-zeroes the view."""

    def __init__(self, *, method: str = "markers") -> None:
        self.method = method
        self._estimator: Estimator | None = None
        self._rezero = True
        self._stored: np.ndarray | None = None  # the set's stored reference, when it has one
        self._stored_key: object = None
        self._live_zero = False  # the operator re-zeroed on a live frame since the stored one was set
        self.source = "the first live frame"  # what the live force is zeroed on, for the page
        self.history: deque[tuple[float, float, float, float]] = deque()  # (t, fx, fy, fz)
        self.error: str | None = None

    def rezero(self) -> None:
        """Zero the live view on the next frame (the episodes keep the stored reference)."""
        self._rezero = True
        self._live_zero = True

    def use_reference(self, rgb: np.ndarray | None, *, key: object = None) -> None:
        """Zero on this stored no-contact frame (None: on live frames). Cheap when `key` is unchanged, so every
        tab's refresh may call it."""
        if key == self._stored_key and (rgb is None) == (self._stored is None):
            return
        self._stored, self._stored_key = rgb, key
        self._live_zero = False
        self._rezero = True

    def update(self, frame: Frame) -> np.ndarray | None:
        try:
            if self._rezero or self._estimator is None:
                stored = self._stored
                if stored is not None and not self._live_zero and stored.shape == frame.rgb.shape:
                    self._estimator = Estimator(stored, method=self.method)
                    self.source = "the recording set's stored reference (what the episodes carry)"
                else:
                    self._estimator = Estimator(frame.rgb, method=self.method)
                    self.source = "a live frame" + (
                        " (re-zeroed: the episodes carry the stored reference)" if stored is not None else ""
                    )
                self._rezero = False
            force = self._estimator(frame.rgb)
            self.error = None
        except ValueError as e:  # e.g. no markers found on the reference: say so, keep streaming the image
            self.error = f"virtual force unavailable: {e}"
            self._estimator = None
            return None
        now = time.monotonic()
        self.history.append((now, float(force[0]), float(force[1]), float(force[2])))
        while self.history and self.history[0][0] < now - FORCE_HISTORY_S:
            self.history.popleft()
        return force


def draw_force(
    rgb: np.ndarray, force: np.ndarray | None, *, shear_px: float = 6.0, fz_full: float = 0.08
) -> np.ndarray:
    """The tactile frame with the shear as an arrow from the centre and fz as a gauge on the right edge."""
    out = rgb.copy()
    h, w = out.shape[:2]
    if force is None or not np.all(np.isfinite(force)):
        cv2.putText(
            out, "no force", (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 80, 80), 1, cv2.LINE_AA
        )
        return out
    cx, cy = w // 2, h // 2
    tip = (int(cx + force[0] * shear_px), int(cy + force[1] * shear_px))
    cv2.arrowedLine(out, (cx, cy), tip, (255, 220, 0), 2, cv2.LINE_AA, tipLength=0.25)
    level = float(np.clip(abs(force[2]) / fz_full, 0.0, 1.0))
    x0, y0, y1 = w - 18, 10, h - 10
    cv2.rectangle(out, (x0, y0), (x0 + 10, y1), (60, 60, 60), -1)
    top = int(y1 - level * (y1 - y0))
    colour = (80, 220, 80) if level < 0.6 else (255, 170, 0) if level < 0.9 else (255, 60, 60)
    cv2.rectangle(out, (x0, top), (x0 + 10, y1), colour, -1)
    cv2.putText(out, "fz", (x0 - 4, y1 + 0), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"cannot encode a {rgb.shape} frame as JPEG")
    return data.tobytes()


def show_jpeg(handle: viser.GuiImageHandle, data: bytes) -> None:
    """Send already-encoded JPEG bytes to an image element (viser would re-encode a numpy image per tab)."""
    handle._data = data


class LiveFeed:
    def __init__(
        self,
        server: viser.ViserServer,
        latest: Callable[[str], Frame | None],
        streams: list[str],
        *,
        tactile: str | None = "tactile",
        rate_hz: float = 30.0,
        width: int = LIVE_WIDTH,
    ) -> None:
        self.server = server
        self.latest = latest
        self.streams = streams
        self.tactile = tactile
        self.period = 1.0 / rate_hz
        self.width = width
        self.force = ForceTracker()
        self.last_force: np.ndarray | None = None
        self._tabs: dict[int, _Tab] = {}
        self._encoded: dict[str, tuple[int, bytes]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-feed", daemon=True)

    def start(self) -> LiveFeed:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def attach(self, client: viser.ClientHandle, images: dict[str, viser.GuiImageHandle]) -> None:
        with self._lock:
            self._tabs[client.client_id] = _Tab(client, images, delivered={s: deque() for s in images})

    def detach(self, client_id: int) -> None:
        with self._lock:
            self._tabs.pop(client_id, None)

    def rates(self, client_id: int) -> dict[str, float]:
        """Frames per second actually sent to a tab, per stream, over the last 2 s."""
        with self._lock:
            tab = self._tabs.get(client_id)
            if tab is None:
                return {}
            now = time.monotonic()
            return {s: sum(1 for t in q if t >= now - 2.0) / 2.0 for s, q in tab.delivered.items()}

    def rtt_ms(self, client_id: int) -> float | None:
        tab = self._tabs.get(client_id)
        return None if tab is None else tab.rtt_ms

    # ---- the feed thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as e:  # a bad frame must not end the live views for good
                print(f"[live] {e!r}")
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay < -self.period:  # fell behind (a stall): skip ahead instead of bursting
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _step(self) -> None:
        for stream in self.streams:
            frame = self.latest(stream)
            if frame is None:
                continue
            seq = frame.stamp.seq
            if stream in self._encoded and self._encoded[stream][0] == seq:
                continue
            rgb = frame.rgb
            if rgb.shape[1] > self.width:
                height = round(rgb.shape[0] * self.width / rgb.shape[1])
                rgb = cv2.resize(rgb, (self.width, height), interpolation=cv2.INTER_AREA)
            if stream == self.tactile:
                self.last_force = self.force.update(frame)
                rgb = draw_force(rgb, self.last_force)
            self._encoded[stream] = (seq, encode_jpeg(rgb))
        now = time.monotonic()
        with self._lock:
            tabs = list(self._tabs.values())
        for tab in tabs:
            if tab.pending is not None:
                if tab.pending.done():
                    with contextlib.suppress(Exception):
                        tab.rtt_ms = tab.pending.result() * 1e3
                    tab.pending = None
                elif now - tab.sent_at < PING_TIMEOUT_S:
                    continue  # still reading what it was sent: skip this tick for this tab
            sent = False
            for stream, handle in tab.images.items():
                encoded = self._encoded.get(stream)
                if encoded is None or tab.sent_seq.get(stream) == encoded[0]:
                    continue
                show_jpeg(handle, encoded[1])
                tab.sent_seq[stream] = encoded[0]
                tab.delivered[stream].append(now)
                while tab.delivered[stream] and tab.delivered[stream][0] < now - 2.0:
                    tab.delivered[stream].popleft()
                sent = True
            if sent:
                tab.client.flush()
                tab.pending = self._ping(tab.client.client_id)
                tab.sent_at = now

    def _ping(self, client_id: int) -> Future[float] | None:
        """A ping after what was just queued for this tab; its pong says the tab has read all of it."""
        websock = self.server._websock_server
        loop = websock._background_event_loop
        connection = websock._live_connections.get(client_id)
        if loop is None or connection is None:
            return None

        async def ping() -> float:
            await asyncio.sleep(0.002)  # let viser's sender write the flushed frames to the socket first
            pong = await connection.ping()
            return await pong

        return asyncio.run_coroutine_threadsafe(ping(), loop)
