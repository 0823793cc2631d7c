"""A slow client: does the live view stay live when the link cannot carry every frame?

    PYTHONPATH=. .venv/bin/python -m bench.web_slow_client [--mbytes-per-s 0.25] [--seconds 12]

The page is opened in headless Chromium through a TCP proxy that carries the server -> browser direction at
a fixed bandwidth (a weak Wi-Fi link), below what three live views at full rate need. Measured twice on the
same app, first with the live feed's flow control (a websocket ping after each batch, nothing new until the
pong), then without it (the feed sends every frame, as plain Viser would):
- lag: the app changes a text element on the page every 0.5 s; the page timestamps when each change shows.
  Everything the server sends shares one socket, so this is how far behind the whole page is, live views too.
- the frames per second the three live views show.
Both on one 2-core machine with the app and its simulated rig; quote medians and ratios.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.web_app import COUNT_FRAMES
from tests.browser import chromium, open_app
from web.app import App, AppOptions
from web.record import Setup

WATCH_PROBES = """() => { window.__probes = {};
  // the element showing the probe text, found once; watching only it keeps the observer cheap
  const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  let node = null;
  while (walker.nextNode()) {
    if (walker.currentNode.textContent.includes("probe-start")) { node = walker.currentNode; break; }
  }
  const box = node.parentElement.parentElement;
  new MutationObserver(() => {
    const m = box.textContent.match(/probe-(\\d+)/);
    if (m && !(m[1] in window.__probes)) window.__probes[m[1]] = performance.timeOrigin + performance.now();
  }).observe(box, {subtree: true, childList: true, characterData: true});
}"""


class ThrottlingProxy:
    """127.0.0.1:port -> target, with the target -> client direction limited to `rate` bytes per second.

    It reads from the server only as fast as it can pass bytes on, so the backlog stays in the server's
    socket, as it does behind a slow link."""

    def __init__(self, target_port: int, rate: float) -> None:
        self.target_port = target_port
        self.rate = rate
        self.port = 0
        self.sent = 0
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> ThrottlingProxy:
        self._thread.start()
        self._ready.wait(5)
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        server = self._loop.run_until_complete(asyncio.start_server(self._serve, "127.0.0.1", 0))
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        self._loop.run_forever()

    async def _serve(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        server_r, server_w = await asyncio.open_connection("127.0.0.1", self.target_port, limit=16384)

        async def pipe(r: asyncio.StreamReader, w: asyncio.StreamWriter, throttle: bool) -> None:
            with contextlib.suppress(ConnectionError, asyncio.CancelledError):
                while chunk := await r.read(16384):
                    w.write(chunk)
                    await w.drain()
                    if throttle:
                        self.sent += len(chunk)
                        await asyncio.sleep(len(chunk) / self.rate)
            with contextlib.suppress(Exception):
                w.close()

        await asyncio.gather(pipe(server_r, client_w, True), pipe(client_r, server_w, False))


def measure(app: App, page: Any, proxy: ThrottlingProxy, seconds: float, label: str) -> None:
    marker = app.server.gui.add_markdown("probe-start")
    page.get_by_text("probe-start").first.wait_for(state="attached", timeout=60_000)
    page.evaluate(WATCH_PROBES)
    page.evaluate(f"(s) => {{ window.__frames = ({COUNT_FRAMES})(s); }}", seconds)
    sent_at: dict[str, float] = {}
    bytes0, t0 = proxy.sent, time.monotonic()
    for i in range(int(seconds / 0.5)):
        marker.content = f"probe-{i}"
        sent_at[str(i)] = time.time() * 1e3
        time.sleep(0.5)
    shown = page.evaluate("() => window.__frames")
    time.sleep(2.0)  # the last probes may still be in flight
    seen = page.evaluate("() => window.__probes")
    rate = (proxy.sent - bytes0) / (time.monotonic() - t0) / 1e6
    lags = [seen[k] - sent_at[k] for k in sent_at if k in seen]
    missing = len(sent_at) - len(lags)
    marker.remove()
    if not lags:
        print(
            f"{label}: not one change shown within 2 s of the end: the page is more than {seconds + 2:g} s behind"
        )
    else:
        late = lags[len(lags) // 2 :]  # the second half: after any start-up backlog
        print(
            f"{label}: lag median {statistics.median(lags):.0f} ms, second half median "
            f"{statistics.median(late):.0f} ms, max {max(lags):.0f} ms"
            + (f", {missing} changes not shown within 2 s of the end" if missing else "")
        )
    fps = ", ".join(f"{n} {f:.1f}" for n, f in zip(("front", "wrist", "tactile"), shown, strict=False))
    print(f"{label}: live views show {fps} fps; link carried {rate:.2f} MB/s")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--mbytes-per-s", type=float, default=0.25, help="the link's bandwidth, server -> page"
    )
    parser.add_argument("--seconds", type=float, default=12.0, help="how long each case is measured")
    args = parser.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    with tempfile.TemporaryDirectory() as tmp:
        options = AppOptions(Path(tmp), port=port, setup=Setup(countdown_s=0))
        with (
            App(options) as app,
            ThrottlingProxy(port, args.mbytes_per_s * 1e6) as proxy,
            chromium() as browser,
        ):
            page = open_app(browser, f"http://127.0.0.1:{proxy.port}")
            page.locator("img[src^='blob:']").nth(2).wait_for(timeout=120_000)
            time.sleep(3.0)
            print(f"link: {args.mbytes_per_s:g} MB/s from the app to the page")
            measure(app, page, proxy, args.seconds, "with flow control   ")
            app.feed._ping = lambda client_id: None  # type: ignore[method-assign]  # every frame, as plain Viser
            measure(app, page, proxy, args.seconds, "without flow control")


if __name__ == "__main__":
    main()
