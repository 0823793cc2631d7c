"""The app in headless Chromium: start-up, live-view frame rates while recording, click -> server latency.

    .venv/bin/python -m bench.web_app [--seconds 10] [--clicks 20]

1. Start-up: `App.__enter__` (rig live, server bound) and page load -> controls drawn in the browser.
2. Live views: while an episode records, the frames per second each live view (<img>) actually shows in the
   browser, counted in the page; the rate the server sent to that tab; and the recorder's own drops for that
   episode (must be 0: the live views never cost the recording a frame).
3. Click latency: the browser's click time (a capturing listener in the page) to the moment the session
   changes state on the server, over N clicks on Success / Failure in review; median and p90 in ms.
Chromium renders WebGL in software here, on the same 2 cores as the app and its simulated rig.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from collect.recorder.recorder import RecorderSettings
from tests.browser import button, chromium, open_app
from web.app import App, AppOptions
from web.record import Setup

COUNT_FRAMES = """(seconds) => new Promise(resolve => {
  const images = Array.from(document.querySelectorAll("img[src^='blob:']")).slice(0, 3);
  const counts = images.map(() => 0);
  const observers = images.map((img, i) => {
    const o = new MutationObserver(() => { counts[i] += 1; });
    o.observe(img, {attributes: true, attributeFilter: ["src"]});
    return o;
  });
  setTimeout(() => { observers.forEach(o => o.disconnect()); resolve(counts.map(c => c / seconds)); },
             seconds * 1000);
})"""
CLICK_CLOCK = """() => { window.__clicks = [];
  document.addEventListener("click", () => window.__clicks.push(performance.timeOrigin + performance.now()), true); }"""


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to count live frames")
    parser.add_argument("--clicks", type=int, default=20)
    parser.add_argument("--port", type=int, default=8765)
    args = parser.parse_args()
    settings = RecorderSettings(min_free_bytes=1 << 26, planned_margin=0)
    with tempfile.TemporaryDirectory() as tmp:
        options = AppOptions(Path(tmp), port=args.port, settings=settings, setup=Setup(countdown_s=0))
        with App(options) as app, chromium() as browser:
            print(f"start-up: app ready in {app.started_s:.2f} s")
            t0 = time.perf_counter()
            page = open_app(browser, app.url)
            page.locator("img[src^='blob:']").nth(2).wait_for()
            print(f"start-up: page controls and first live frames in {time.perf_counter() - t0:.1f} s")
            time.sleep(3.0)  # the first WebGL frames in software are slow: let the page settle

            button(page, "Start").click()
            page.get_by_text("● REC").first.wait_for()
            shown = page.evaluate(COUNT_FRAMES, args.seconds)
            client_id = max(tab.record.client.client_id for tab in app.tabs())
            sent = app.feed.rates(client_id)
            button(page, "Stop").click()
            page.get_by_text("Review the episode").first.wait_for()
            result = app.session.last_result
            assert result is not None
            recorder_drops = sum(s.recorder_dropped for s in result.sync.streams)
            for name, fps in zip(("front", "wrist", "tactile"), shown, strict=False):
                print(
                    f"live view {name:8s}: {fps:5.1f} fps shown in the browser, {sent.get(name, 0):5.1f} fps sent"
                )
            health = {h.name: h.rate_hz for h in app.session.status().health}
            print(f"device rates meanwhile: {', '.join(f'{k} {v:.0f} Hz' for k, v in health.items())}")
            print(f"recording: {result.duration_s:.1f} s, recorder drops {recorder_drops} (must be 0)")

            changes: list[float] = []
            app.session.on_change(lambda: changes.append(time.time() * 1e3))
            page.evaluate(CLICK_CLOCK)
            latencies = []
            for i in range(args.clicks):
                before = len(changes)
                button(page, "Success" if i % 2 == 0 else "Failure").click()
                deadline = time.monotonic() + 10
                while len(changes) == before and time.monotonic() < deadline:
                    time.sleep(0.001)
                clicks = page.evaluate("() => window.__clicks")
                if len(changes) > before and len(clicks) > i:
                    latencies.append(changes[before] - clicks[i])
            latencies.sort()
            p90 = latencies[int(0.9 * (len(latencies) - 1))]
            print(
                f"click -> server reacts: median {statistics.median(latencies):.1f} ms, p90 {p90:.1f} ms "
                f"over {len(latencies)} clicks (target < 100 ms)"
            )
            button(page, "Discard").click()


if __name__ == "__main__":
    main()
