"""App soak with a browser attached: the app on the simulated rig and one headless Chromium page for a long time,
recording episodes back to back through the page's own buttons, watching drops, memory, files and threads.

    PYTHONPATH=. .venv/bin/python -m bench.web_soak --minutes 30
    PYTHONPATH=. .venv/bin/python -m bench.web_soak --minutes 2 --episode-seconds 15   # a quick check

The page ticks Autopilot in Setup (the sim's scripted operator moves the arm); then the soak's clock starts and
the page repeats Start, Stop after --episode-seconds, Success, Keep, each a click event on the page's button
(--mouse: a real mouse click), for --minutes; the server's session is only read, never driven. Every ~2 s it
samples the app process (RSS, open files, threads; the Playwright client shares it), the Chromium processes
(RSS summed over them, so pages they share count once per process) and the frames per second the live feed
sent the tab.

Dropped frames are split by cause as in bench/soak.py: `recorder` drops are samples the recorder refused
because its queues were full (the target is 0); `device` drops are frame-counter gaps the simulator injects on
purpose. "Early" is minute 1-2 of the soak (minute 0 is warm-up); on runs shorter than 4 minutes a "minute" is
a quarter of the run.
"""

from __future__ import annotations

import re
import socket
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
import tyro
from playwright.sync_api import Error as PlaywrightError
from playwright.sync_api import expect

from bench.soak import print_drops
from bench.web_app import COUNT_FRAMES
from collect.recorder.recorder import EpisodeResult, RecorderSettings
from tests.browser import button, chromium, open_app
from web.app import App, AppOptions
from web.record import Setup

CAMERAS = ("front", "wrist", "tactile")  # the live views, in the page's order
REC = re.compile(r"● REC \d\d:")


@dataclass
class Args:
    minutes: float = 30.0  # how long the page stays attached; episodes back to back until the last one fits
    episode_seconds: float = 20.0  # each episode: Start, this long recording, Stop, Success, Keep
    autopilot: bool = True  # tick Autopilot in the page's Setup so that the arm moves (sim rig)
    mouse: bool = False  # real mouse clicks instead of DOM click events (slow under load: see `click`)
    sample_s: float = 2.0  # sampling period of memory, files, threads and live-view rates
    port: int = 0  # the app's port (0: a free one)


@dataclass(frozen=True)
class Sample:
    t: float  # seconds since the page was opened
    rss: int  # the app process, bytes
    fds: int
    threads: int
    chromium_rss: int  # all Chromium processes together, bytes
    sent: dict[str, float]  # live view -> frames per second the server sent the tab (last 2 s)


@dataclass
class Episode:
    result: EpisodeResult
    sim_success: bool | None  # the simulator's verdict, shown in the review
    shown: list[float]  # frames per second each live view showed in the page while it recorded
    steps: dict[str, float]  # click -> the page shows its effect, seconds, per button
    wall_s: float  # Start to Keep done


@dataclass
class Watch:
    """What the sampling thread collects while the main thread drives the page."""

    samples: list[Sample] = field(default_factory=list)
    device_errors: set[str] = field(default_factory=set)
    stop: threading.Event = field(default_factory=threading.Event)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def chromium_rss(proc: psutil.Process) -> int:
    total = 0
    for child in proc.children(recursive=True):
        try:
            if "chrom" in child.name().lower():
                total += child.memory_info().rss
        except psutil.Error:  # a renderer that just ended
            continue
    return total


def watch(app: App, client_id: int, period_s: float, into: Watch) -> None:
    proc = psutil.Process()
    t0 = time.monotonic()
    while not into.stop.wait(period_s):
        into.samples.append(
            Sample(
                t=time.monotonic() - t0,
                rss=proc.memory_info().rss,
                fds=proc.num_fds(),
                threads=proc.num_threads(),
                chromium_rss=chromium_rss(proc),
                sent=app.feed.rates(client_id),
            )
        )
        into.device_errors.update(f"{k}: {v}" for k, v in app.session.status().errors.items())


def visible(page: Any, text: str | re.Pattern[str]) -> Any:
    return page.get_by_text(text).filter(visible=True).first


def click(target: Any, *, mouse: bool) -> None:
    """Click `target` once it is visible and enabled. By default the click is a DOM click event on the
    element, so the page's own handler sends what a click sends; `mouse` makes it a real mouse click instead,
    whose trip through Chromium's input pipeline waits on the renderer: on a loaded 2-core machine with software
    WebGL drawing the moving arm, that costs seconds to tens of seconds a click, and fewer episodes a run."""
    target.wait_for()
    expect(target).to_be_enabled(timeout=90_000)
    if mouse:
        target.click(force=True)  # the buttons never move: skip Playwright's wait for a stable layout
    else:
        target.dispatch_event("click")


def tick_autopilot(page: Any, app: App, *, mouse: bool) -> None:
    """Open the page's Setup folder and tick Autopilot; wait until the server's setup has it."""
    click(visible(page, re.compile(r"^\s*Setup\s*$")), mouse=mouse)
    click(page.get_by_label("Autopilot (sim operator)"), mouse=mouse)
    deadline = time.monotonic() + 30.0
    while not app.session.status().setup.autopilot:
        if time.monotonic() > deadline:
            raise RuntimeError("ticking Autopilot in the page did not reach the session")
        time.sleep(0.1)


def record_one(page: Any, app: App, seconds: float, *, mouse: bool) -> Episode:
    """One episode through the page's buttons: Start, `seconds` of recording, Stop, Success, Keep."""
    steps: dict[str, float] = {}

    def press(name: str, shows: str | re.Pattern[str]) -> None:
        t0 = time.perf_counter()
        click(button(page, name), mouse=mouse)
        visible(page, shows).wait_for()
        steps[name] = time.perf_counter() - t0

    t0 = time.perf_counter()
    press("Start", REC)
    shown = page.evaluate(COUNT_FRAMES, seconds)  # counting the shown frames is the wait
    press("Stop", "Review the episode")
    result, review = app.session.last_result, app.session.status().review
    assert result is not None and review is not None, "the page shows a review the session does not have"
    press("Success", "label: success")
    press("Keep", "Ready to record")
    return Episode(result, review.sim_success, list(shown), steps, time.perf_counter() - t0)


def median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def mib(values: list[int]) -> str:
    return f"{median([float(v) for v in values]) / 2**20:.0f} MiB" if values else "n/a"


@dataclass(frozen=True)
class Totals:
    """What the run ended with, beside the episodes and the samples."""

    recorded: int  # episodes the session recorded (the kept ones and any cut off by a failure)
    failure: str | None  # why the run stopped early, if it did
    kept_files: int  # .mcap files in the recording set at the end
    connects: int  # websocket connections of tabs over the run


def report(args: Args, episodes: list[Episode], totals: Totals, into: Watch) -> None:
    samples = into.samples
    print(
        f"episodes recorded {totals.recorded}, kept {len(episodes)}"
        + (f"; the run stopped early: {totals.failure}" if totals.failure else "")
    )
    sim_ok = sum(1 for e in episodes if e.sim_success)
    print(
        f"the simulator's verdict (autopilot {'on' if args.autopilot else 'off'}): success in {sim_ok}/{len(episodes)}"
    )

    print_drops([e.result for e in episodes])
    ended_badly = [
        f"{e.result.path.name}: {e.result.outcome.stop_reason} {e.result.outcome.notes}".strip()
        for e in episodes
        if e.result.outcome.stop_reason != "completed"  # notes alone (what a device noted) are no error
    ]
    print(f"episodes that ended with an error: {len(ended_badly)}" + "".join(f"\n  {x}" for x in ended_badly))
    print(
        f"device errors seen by the app: {len(into.device_errors)}"
        + "".join(f"\n  {x}" for x in sorted(into.device_errors))
    )
    if not samples:
        print("no samples (the run ended before the first one)")
        return

    end = samples[-1].t
    minute = min(60.0, args.minutes * 60 / 4)
    early = [s for s in samples if minute <= s.t < 2 * minute]
    late = [s for s in samples if s.t >= end - minute]
    warm = next((s for s in samples if s.t >= minute), samples[-1])
    last = samples[-1]
    print(
        f"app RSS: median early ({minute:.0f}-{2 * minute:.0f} s) {mib([s.rss for s in early])}, "
        f"last {minute:.0f} s {mib([s.rss for s in late])}; peak {max(s.rss for s in samples) / 2**20:.0f} MiB"
    )
    print(f"app open files: {warm.fds} -> {last.fds} (max {max(s.fds for s in samples)})")
    print(f"app threads: {warm.threads} -> {last.threads} (max {max(s.threads for s in samples)})")
    print(
        f"Chromium RSS (summed over its processes): early {mib([s.chromium_rss for s in early])} -> "
        f"late {mib([s.chromium_rss for s in late])}; peak {max(s.chromium_rss for s in samples) / 2**20:.0f} MiB"
    )
    for i, name in enumerate(CAMERAS):
        sent = sorted(s.sent.get(name, 0.0) for s in samples if s.t >= minute) or [0.0]
        shown = [e.shown[i] for e in episodes if len(e.shown) > i]
        print(
            f"live view {name:8s}: sent median {median(sent):4.1f} fps (p10 {sent[len(sent) // 10]:4.1f}) after "
            f"warm-up; shown in the page while recording, median over episodes {median(shown):4.1f} fps"
        )
    steps = ", ".join(
        f"{name} {median([e.steps[name] for e in episodes]):.2f} s (max {max(e.steps[name] for e in episodes):.2f})"
        for name in (episodes[0].steps if episodes else {})
    )
    print(f"click -> the page shows it, median over episodes: {steps or 'n/a'}")
    print(f"tab connections: {totals.connects} (1: the page stayed attached the whole run)")
    print(f"kept .mcap files on disk: {totals.kept_files} (episodes kept: {len(episodes)})")
    print(f"samples: {len(samples)} over {end:.0f} s")


def main(args: Args) -> None:
    if args.episode_seconds <= 0 or args.minutes * 60 < args.episode_seconds:
        raise SystemExit("--minutes must leave room for at least one --episode-seconds episode")
    settings = RecorderSettings(min_free_bytes=1 << 26, planned_margin=0)
    setup = Setup(countdown_s=0, reset_s=0)
    episodes: list[Episode] = []
    failure: str | None = None
    into = Watch()
    connects: list[int] = []
    with tempfile.TemporaryDirectory(prefix="vtam-web-soak-") as tmp:
        options = AppOptions(
            Path(tmp) / "data", port=args.port or free_port(), settings=settings, setup=setup
        )
        with App(options) as app, chromium() as browser:
            app.server.on_client_connect(lambda client: connects.append(client.client_id))
            print(
                f"web soak: {args.minutes:g} min with one Chromium page on {app.url}, "
                f"episodes of {args.episode_seconds:g} s, data in {options.data}",
                flush=True,
            )
            page = open_app(browser, app.url)
            client_id = max(tab.record.client.client_id for tab in app.tabs())
            sampler = threading.Thread(target=watch, args=(app, client_id, args.sample_s, into), daemon=True)
            proc = psutil.Process()
            t_open = t_start = time.monotonic()
            cpu0 = sum(proc.cpu_times()[:2])
            try:
                page.locator("img[src^='blob:']").nth(2).wait_for()
                drawn = time.monotonic() - t_open
                if args.autopilot:
                    tick_autopilot(page, app, mouse=args.mouse)
                # the soak's clock starts now: the set-up is slow while Chromium warms up, and is not the soak
                t_start, cpu0 = time.monotonic(), sum(proc.cpu_times()[:2])
                t_end = t_start + args.minutes * 60
                sampler.start()
                print(
                    f"page set up: live views drawn {drawn:.1f} s after the page opened"
                    + (f", Autopilot ticked at {t_start - t_open:.1f} s" if args.autopilot else "")
                    + "; the soak starts now",
                    flush=True,
                )
                # the next episode starts only if it fits, as long as the last one took
                needs = args.episode_seconds + 5.0
                while time.monotonic() + needs < t_end:
                    episodes.append(record_one(page, app, args.episode_seconds, mouse=args.mouse))
                    needs = max(args.episode_seconds + 5.0, episodes[-1].wall_s)
                    if len(episodes) % 10 == 0:
                        print(f"  {len(episodes)} episodes kept", flush=True)
                while time.monotonic() < t_end:  # the page stays attached, idle, to the end
                    page.wait_for_timeout(1000)
            except (PlaywrightError, RuntimeError, AssertionError) as e:
                failure = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            into.stop.set()
            if sampler.ident is not None:
                sampler.join()
            wall, cpu = time.monotonic() - t_start, sum(proc.cpu_times()[:2]) - cpu0
            totals = Totals(
                recorded=app.session.status().episodes_in_set,
                failure=failure,
                kept_files=len(list((app.data.root / "recordings" / setup.recordings).glob("*.mcap"))),
                connects=len(connects),
            )
            report(args, episodes, totals, into)
            for role, device in app.session.rig.devices.items():  # the cause of the device drops above
                if hasattr(device, "frame_counts"):  # a simulated camera or GelSight
                    counts = ", ".join(f"{v} {k}" for k, v in device.frame_counts().items())
                    print(f"sim {role:8s} since the app started: {counts} (the host was too busy)")
            print(
                f"app process CPU (sim rig, recorder, live feed, server): {cpu / wall:.2f} cores over {wall:.0f} s"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))
