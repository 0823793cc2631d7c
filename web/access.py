"""Access control in front of Viser, which has neither authentication nor an Origin check (Viser 1.1.1).

Two guards, both on the server side of the app's websocket:

- The Origin check, at the handshake: a websocket whose `Origin` is not the app's own (`http://` or `https://`
  followed by the request's `Host`) is refused with HTTP 403 before Viser sees it, so a web page the operator
  has open elsewhere cannot drive the rig. Bound to loopback, the `Host` itself must name loopback too
  (localhost, 127.x, ::1): that stops DNS rebinding, where a page's own name is pointed at 127.0.0.1 so that
  its Origin matches its Host. A handshake without an Origin is let through: browsers always send one on a
  websocket, so such a client is a program run on a machine that can reach the port, not a web page; when a
  token is set it must pass the token form like any tab.
- The token gate, when a token is set: a new connection receives only what is sent to it alone (the token
  form); Viser's broadcast (the 3-d scene, the theme, everything shared) is held back and every message it
  sends is dropped except its camera pose and its input to the form, until the right token is entered.
  Wrong tries are serialised across all tabs and each costs `WRONG_TOKEN_DELAY_S`.

Viser builds its websocket server inside a thread-local closure, so the hooks wrap three names it looks up at
call time: `websockets.asyncio.server.serve` (only while the app's `ViserServer` is being built) and
`viser.infra._infra._message_producer` / `_message_consumer` (process-wide, inert for connections without a
gate). If any of them is missing, the app refuses to start instead of serving without the checks.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import ipaddress
import threading
import weakref
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import websockets.asyncio.server as websockets_server
from viser import _messages
from viser.infra import _infra
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

WRONG_TOKEN_DELAY_S = 1.0

Outcome = Literal["opened", "wrong", "busy"]


class AccessSetupError(RuntimeError):
    """Viser's structure changed: the checks could not be put in front of it."""


def is_loopback(host: str) -> bool:
    """Whether `host` (a bind address or a host name without port) stays on this machine."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _hostname(host_header: str) -> str:
    """`example.org:8080` -> `example.org`, `[::1]:8080` -> `::1`."""
    if host_header.startswith("["):
        return host_header[1 : host_header.find("]")]
    return host_header.rsplit(":", 1)[0] if host_header.count(":") == 1 else host_header


def refusal(headers: Headers, *, loopback: bool) -> str | None:
    """Why a websocket handshake with these headers is refused, or None when it is not."""
    host = headers.get("Host")
    if not host:
        return "the request names no Host"
    host = host.strip().lower()
    if loopback and not is_loopback(_hostname(host)):
        return f"Host {host!r} is not this machine (the app serves on loopback only)"
    origin = headers.get("Origin")
    if origin is None:
        return None  # not a browser (see the module's docstring)
    if origin.strip().lower() not in (f"http://{host}", f"https://{host}"):
        return f"Origin {origin!r} is not the app's own ({host})"
    return None


@dataclass
class _Gate:
    """One connection's state while a token is required."""

    access: Access
    opened: asyncio.Event = field(default_factory=asyncio.Event)
    inputs: set[str] = field(default_factory=set)  # uuids of the token form's handles: the only input let in
    trying: bool = False


_gates: weakref.WeakKeyDictionary[Any, _Gate] = weakref.WeakKeyDictionary()  # keyed by websocket connection
_install_lock = threading.Lock()
_serve_lock = threading.Lock()


def _admits(gate: _Gate, message: object) -> bool:
    if gate.opened.is_set() or isinstance(message, _messages.ViewerCameraMessage):
        return True  # the camera pose is what makes Viser announce the client (and so show it the form)
    return isinstance(message, _messages.GuiUpdateMessage) and message.uuid in gate.inputs


def _install_gate_hooks() -> None:
    """Wrap Viser's per-connection producer and consumer once per process."""
    with _install_lock:
        if getattr(_infra, "_vtam_gated", False):
            return
        producer = getattr(_infra, "_message_producer", None)
        consumer = getattr(_infra, "_message_consumer", None)
        if producer is None or consumer is None:
            raise AccessSetupError(
                "viser.infra._infra has no _message_producer/_message_consumer: this Viser is not the 1.1.1 the "
                "token gate was written for; pin viser==1.1.1 or update web/access.py"
            )

        async def gated_producer(
            websocket: Any, buffer: Any, client_id: int, *args: Any, **kwargs: Any
        ) -> None:
            gate = _gates.get(websocket)
            if gate is None:
                await producer(websocket, buffer, client_id, *args, **kwargs)
                return
            by_client = gate.access._gate_by_client
            by_client[client_id] = gate
            try:
                if buffer.persistent_messages:  # the broadcast buffer, shared by every tab
                    await gate.opened.wait()
                await producer(websocket, buffer, client_id, *args, **kwargs)
            finally:  # the connection ended (both producers end with it): a tab that never connected fully too
                if by_client.get(client_id) is gate:
                    del by_client[client_id]

        async def gated_consumer(
            websocket: Any, handle: Callable[[Any], None], *args: Any, **kwargs: Any
        ) -> None:
            gate = _gates.get(websocket)
            if gate is None:
                await consumer(websocket, handle, *args, **kwargs)
                return

            def filtered(message: Any) -> None:
                if _admits(gate, message):
                    handle(message)

            await consumer(websocket, filtered, *args, **kwargs)

        _infra._message_producer = gated_producer
        _infra._message_consumer = gated_consumer  # type: ignore[assignment]
        _infra._vtam_gated = True  # type: ignore[attr-defined]


class Access:
    """The app's access policy: `token` None needs none (loopback only); `loopback`: the address bound."""

    def __init__(self, token: str | None, *, loopback: bool) -> None:
        if token is not None and not token.strip():
            raise ValueError(
                "the access token is empty: give a non-empty one (e.g. secrets.token_urlsafe(16))"
            )
        if not loopback and token is None:
            raise ValueError("serving beyond loopback needs an access token (--token or VTAM_APP_TOKEN)")
        self._token = token.strip().encode() if token is not None else None
        self.loopback = loopback
        self._gate_by_client: dict[int, _Gate] = {}
        self._tries = asyncio.Lock()  # wrong tries are serialised across all tabs: no parallel guessing
        self.refused = 0  # handshakes refused by the Origin check

    @property
    def required(self) -> bool:
        return self._token is not None

    # ---- the handshake -------------------------------------------------------------------------------------
    def _check_handshake(self, connection: Any, request: Request) -> Response | None:
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return None  # the page's static files: public
        reason = refusal(request.headers, loopback=self.loopback)
        if reason is not None:
            self.refused += 1
            return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", Headers(), f"{reason}\n".encode())
        if self.required:
            _gates[connection] = _Gate(self)
        return None

    @contextlib.contextmanager
    def guarding(self) -> Iterator[None]:
        """Build the `ViserServer` inside this: its websocket server gets the Origin check and the gate."""
        _install_gate_hooks()
        original = websockets_server.serve
        calls = 0

        def serve(handler: Callable[..., Awaitable[None]], *args: Any, **kwargs: Any) -> Any:
            nonlocal calls
            if getattr(handler, "__module__", None) != _infra.__name__:
                return original(handler, *args, **kwargs)  # another server in this process: untouched
            calls += 1
            inner = kwargs.pop("process_request", None)

            def process_request(connection: Any, request: Request) -> Any:
                response = self._check_handshake(connection, request)
                if response is not None or inner is None:
                    return response
                return inner(connection, request)

            return original(handler, *args, process_request=process_request, **kwargs)

        with _serve_lock:
            websockets_server.serve = serve  # type: ignore[assignment,misc]
            try:
                yield
            finally:
                websockets_server.serve = original  # type: ignore[misc]
        if calls == 0:
            raise AccessSetupError(
                "Viser did not start its server through websockets.asyncio.server.serve: the Origin check and "
                "the token gate are not in place; pin viser==1.1.1 or update web/access.py"
            )

    # ---- the gate --------------------------------------------------------------------------------------------
    def is_open(self, client_id: int | None) -> bool:
        """Whether this client may use the app (always, when no token is required)."""
        if not self.required:
            return True
        gate = self._gate_by_client.get(client_id) if client_id is not None else None
        return gate is not None and gate.opened.is_set()

    def admit_inputs(self, client_id: int, uuids: set[str]) -> None:
        """Let this client's input to these handles (the token form) through before it is authenticated."""
        gate = self._gate_by_client.get(client_id)
        if gate is not None:
            gate.inputs |= uuids

    async def try_token(self, client_id: int, attempt: str) -> Outcome:
        """Check `attempt` on Viser's event loop; "busy" while this client's previous try is pending."""
        gate = self._gate_by_client.get(client_id)
        if gate is None or gate.trying or self._token is None:
            return "busy"
        gate.trying = True
        try:
            async with self._tries:
                if hmac.compare_digest(attempt.strip().encode(), self._token):
                    gate.opened.set()  # the broadcast starts: the scene replays into this tab
                    return "opened"
                await asyncio.sleep(WRONG_TOKEN_DELAY_S)
                return "wrong"
        finally:
            gate.trying = False
