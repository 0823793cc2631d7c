"""The app's access control against a real Viser server: the Origin check on the websocket handshake, the token
gate (spoken to in Viser's own wire protocol, then in a real headless Chromium) and `vtam app --host`."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from websockets.datastructures import Headers
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from websockets.sync.connection import Connection
from websockets.typing import Origin, Subprotocol

from collect.config import SimCameraConfig
from collect.recorder.recorder import RecorderSettings
from tests.browser import button, chromium, tab
from web.access import Access, AccessSetupError, is_loopback, refusal
from web.app import App, AppOptions
from web.record import Setup, app_rig

pytestmark = pytest.mark.timeout(300)
TOKEN = "correct-horse-battery"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    small = SimCameraConfig(width=160, height=120)
    base = app_rig(seed=5)
    options = AppOptions(
        data=tmp_path_factory.mktemp("secure") / "data",
        port=free_port(),
        rig=replace(base, devices={**base.devices, "front": small, "wrist": small}),
        settings=RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20),
        setup=Setup(countdown_s=0, operator="ada"),
        token=TOKEN,
    )
    with App(options) as running:
        yield running


def _socket(app: App, origin: str | None) -> Connection:
    return connect(
        app.url.replace("http://", "ws://"),
        origin=Origin(origin) if origin is not None else None,
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
        open_timeout=10,
    )


def _messages(raw: bytes | str) -> list[dict[str, Any]]:
    """One frame of Viser's server-to-client wire format: sizes, zstd'd msgpack, then raw buffers."""
    assert isinstance(raw, bytes)
    size, packed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + packed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _read_until(ws: Connection, seen: list[dict[str, Any]], done: Callable[[dict[str, Any]], bool]) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for message in _messages(ws.recv(timeout=deadline - time.monotonic())):
            seen.append(message)
            if done(message):
                return
    raise AssertionError(f"not received; got {[m['type'] for m in seen]}")


def _mentions(text: str) -> Callable[[dict[str, Any]], bool]:
    return lambda message: text in repr(message)


def _send(ws: Connection, kind: str, **fields: Any) -> None:
    ws.send(msgspec.msgpack.encode({"type": kind, **fields}))


CAMERA = {
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [1.0, 0.0, 0.5],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}


def test_the_origin_and_host_rules() -> None:
    own = Headers({"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:8080"})
    assert refusal(own, loopback=True) is None
    assert (
        refusal(Headers({"Host": "localhost:8080", "Origin": "https://localhost:8080"}), loopback=True)
        is None
    )
    assert refusal(Headers({"Host": "[::1]:8080"}), loopback=True) is None  # no Origin: not a browser
    assert "Origin" in str(
        refusal(Headers({"Host": "127.0.0.1:8080", "Origin": "http://evil.example"}), loopback=True)
    )
    assert "Origin" in str(refusal(Headers({"Host": "127.0.0.1:8080", "Origin": "null"}), loopback=True))
    # DNS rebinding: the page's own name pointed at 127.0.0.1, so its Origin matches its Host
    rebound = Headers({"Host": "evil.example:8080", "Origin": "http://evil.example:8080"})
    assert "Host" in str(refusal(rebound, loopback=True))
    assert refusal(rebound, loopback=False) is None  # beyond loopback the token guards instead
    assert [is_loopback(h) for h in ("127.0.0.1", "localhost", "::1", "0.0.0.0", "", "rig.lab")] == [
        True,
        True,
        True,
        False,
        False,
        False,
    ]


def test_a_websocket_from_another_origin_is_refused_before_viser_sees_it(app: App) -> None:
    refused = app.access.refused
    with pytest.raises(InvalidStatus) as caught:
        _socket(app, "http://evil.example")
    assert caught.value.response.status_code == 403
    assert b"evil.example" in caught.value.response.body
    assert app.access.refused == refused + 1
    with _socket(app, app.url) as ws:  # the app's own page
        _send(ws, "ViewerCameraMessage", **CAMERA)
        _read_until(ws, [], _mentions("Access token"))


def test_a_connection_gets_only_the_token_form_until_it_enters_the_token(app: App) -> None:
    drags: list[int | None] = []
    app.scene.on_target(lambda position, rotation, client_id: drags.append(client_id))
    assert app.session.teleop is not None
    target = app.session.teleop.target()
    pages = len(app.tabs())
    seen: list[dict[str, Any]] = []
    with _socket(app, None) as ws:  # a program, not a browser: it still has to authenticate
        _send(ws, "ViewerCameraMessage", **CAMERA)
        _read_until(ws, seen, _mentions("'Enter'"))
        field, enter = (
            next(m["uuid"] for m in seen if m["type"] == kind)
            for kind in ("GuiTextMessage", "GuiButtonMessage")
        )
        # the gizmo is a node of the shared scene: any client may send it a drag; this one is dropped
        name = app.scene._target.name
        far = (app.scene.target[0] + np.array([0.0, 0.05, 0.0])).tolist()
        drag = {"name": name, "wxyz": [1.0, 0.0, 0.0, 0.0], "position": far, "owner": ""}
        _send(ws, "TransformControlsUpdateMessage", **drag)
        _send(ws, "GuiUpdateMessage", uuid=field, updates={"value": "guess"})
        _send(ws, "GuiUpdateMessage", uuid=enter, updates={"value": True})
        # the answer comes after the drag was handled: messages are handled in order
        _read_until(ws, seen, _mentions("Wrong access token"))
        assert drags == []
        now = app.session.teleop.target()
        assert (target is None and now is None) or (
            target is not None and now is not None and np.allclose(now[0], target[0])
        )
        assert len(app.tabs()) == pages
        shared = {
            "TransformControlsMessage",
            "ThemeConfigurationMessage",
            "GuiImageMessage",
            "GuiTabGroupMessage",
        }
        assert not shared & {m["type"] for m in seen}, (
            "the scene, theme or a view reached an unauthenticated tab"
        )

        _send(ws, "GuiUpdateMessage", uuid=field, updates={"value": TOKEN})
        _send(ws, "GuiUpdateMessage", uuid=enter, updates={"value": True})
        _read_until(ws, seen, lambda m: m["type"] == "TransformControlsMessage")  # the shared scene replays
        _read_until(ws, seen, lambda m: m["type"] == "GuiTabGroupMessage")  # and the tab's own page is built
        deadline = time.monotonic() + 30
        while len(app.tabs()) == pages and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(app.tabs()) == pages + 1
        _send(ws, "TransformControlsUpdateMessage", **drag)  # authenticated now: the same drag is let through
        while not drags and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(drags) == 1 and drags[0] is not None


def test_a_browser_tab_asks_for_the_token_before_showing_anything(app: App) -> None:
    with chromium() as browser:
        page = tab(browser)
        page.goto(app.url)
        # viser's labels point at no input: the input in the row of the label
        rows = page.locator(".mantine-Flex-root").filter(has=page.locator("label", has_text="Access token"))
        field = rows.last.locator("input").first
        field.wait_for()
        assert page.get_by_role("tab", name=re.compile("Record")).count() == 0
        field.fill("not it")  # viser sends the text as it changes, before the click on the same socket
        button(page, "Enter").click()
        page.get_by_text("Wrong access token").first.wait_for()
        assert page.get_by_role("tab", name=re.compile("Record")).count() == 0
        field.fill(TOKEN)
        button(page, "Enter").click()
        page.get_by_role("tab", name=re.compile("Record")).first.wait_for()
        button(page, "Start").wait_for()


def test_vtam_app_beyond_loopback_without_a_token_exits_2_and_says_how(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "VTAM_APP_TOKEN"}
    command = [sys.executable, "-m", "vtam", "app", "--host", "0.0.0.0", "--port", str(free_port())]
    done = subprocess.run(
        [*command, "--data", str(tmp_path / "d")], capture_output=True, text=True, env=env, timeout=60
    )
    assert done.returncode == 2, done.stderr
    assert "VTAM_APP_TOKEN" in done.stderr and "--token" in done.stderr
    assert not (tmp_path / "d").exists()  # nothing was started


def test_the_app_refuses_to_serve_beyond_loopback_without_a_token(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="access token"):
        AppOptions(data=tmp_path, host="0.0.0.0")
    with pytest.raises(ValueError, match="empty"):
        App(AppOptions(data=tmp_path, token=" "))


def test_the_app_does_not_start_when_viser_serves_past_the_checks() -> None:
    """A Viser that no longer starts its server through the hooked call must fail loudly, not serve unchecked."""
    with pytest.raises(AccessSetupError, match="Origin check"), Access(TOKEN, loopback=True).guarding():
        pass  # no server built through websockets' serve
