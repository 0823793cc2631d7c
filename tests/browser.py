"""Headless Chromium for the UI tests and benchmarks: Debian's chromium driven by Playwright.

Playwright's own browser downloads cannot work here, so it drives /usr/bin/chromium with flags that keep it
off the network, each time with a fresh profile.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

CHROMIUM = os.environ.get("VTAM_CHROMIUM", "/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ARTIFACTS = Path(
    os.environ.get("VTAM_ARTIFACTS", Path(__file__).resolve().parents[1] / "build" / "test-artifacts")
)


@contextlib.contextmanager
def chromium(*, width: int = 1440, height: int = 900) -> Iterator[Any]:
    """A fresh persistent browser context (Playwright's BrowserContext): a browser of its own, with its own
    profile. One may be opened while another is open (they share the thread's one Playwright driver, since
    Playwright's sync API cannot start a second one inside the first's event loop)."""
    with tempfile.TemporaryDirectory(prefix="vtam-chromium-") as profile, _driver() as p:
        context = p.chromium.launch_persistent_context(
            profile,
            executable_path=CHROMIUM,
            headless=True,
            args=FLAGS,
            viewport={"width": width, "height": height},
        )
        try:
            yield context
        finally:
            context.close()


_DRIVER: list[Any] = []  # the running Playwright driver, once for each open `chromium()`


@contextlib.contextmanager
def _driver() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    if _DRIVER:
        _DRIVER.append(_DRIVER[0])
        try:
            yield _DRIVER[0]
        finally:
            _DRIVER.pop()
        return
    with sync_playwright() as p:
        _DRIVER.append(p)
        try:
            yield p
        finally:
            _DRIVER.clear()


def open_app(context: Any, url: str, *, timeout_s: float = 90.0) -> Any:
    """A page on the app, once its controls are drawn (software WebGL makes the first frame slow). It takes the
    blank tab the browser opened with, so a browser's first app page is its only tab: Chromium runs no
    animation frames and throttles the timers of a tab in the background, and a click there waits for them.
    A test that needs a second page opens it in a second browser (`chromium()`), never a second tab."""
    page = tab(context, timeout_s=timeout_s)
    page.goto(url)
    button(page, "Start").wait_for()
    return page


def tab(context: Any, *, timeout_s: float = 90.0) -> Any:
    """The browser's blank tab (a new one if it has none) with its default timeout set."""
    blank = [p for p in context.pages if p.url == "about:blank"]
    page = blank[0] if blank else context.new_page()
    page.set_default_timeout(timeout_s * 1e3)
    return page


def button(page: Any, name: str) -> Any:
    """The button whose label is exactly `name` (its icon adds no text)."""
    return page.get_by_role("button", name=re.compile(rf"^\s*{re.escape(name)}\s*$"))


def field(page: Any, label: str) -> Any:
    """The visible input labelled `label`. Viser's <label for> names an id its input does not carry, so
    get_by_label finds nothing: this is the input of the innermost visible row holding both."""
    rows = page.locator("div").filter(visible=True)
    row = rows.filter(has=page.get_by_text(label, exact=True)).filter(has=page.locator("input")).last
    return row.locator("input").first


def screenshot(page: Any, name: str) -> Path:
    """Save `page` as build/test-artifacts/<name>.png."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), timeout=120_000)
    return path
