"""Waiting in tests for something a session's threads make true."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import IO, Any, Protocol


class Ticks(Protocol):
    def tick(self) -> None: ...


def wait_for(
    predicate: Callable[[], object],
    timeout_s: float = 60.0,
    *,
    tick: Ticks | None = None,
    what: str = "the condition",
) -> Any:
    """Poll `predicate` until it returns a true value, and return that value (ticking `tick`, a RecordSession,
    between polls, as the app's loop does); fail the test after `timeout_s`, naming `what` it waited for (a
    timeout is a failure message, not a pacing device: make it generous)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if tick is not None:
            tick.tick()
        if value := predicate():
            return value
        time.sleep(0.02)
    raise AssertionError(f"{what}: not reached in {timeout_s:g} s")


class Lines:
    """What a child process prints on `stream`, read by a thread of its own, so that a test waits for a line with
    `wait_for` and its timeout (a `readline()` in the test blocks past any deadline)."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        threading.Thread(target=self._read, args=(stream,), daemon=True, name="test-lines").start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.append(line)

    def first(self, needle: str, timeout_s: float = 60.0) -> str:
        """The first line containing `needle`, once it is printed."""
        try:
            found = wait_for(
                lambda: next((line for line in self.lines if needle in line), None),
                timeout_s,
                what=f"a line with {needle!r}",
            )
        except AssertionError as e:
            raise AssertionError(f"{e}; it printed: {''.join(self.lines)[-2000:]!r}") from None
        return str(found)


def recorded(
    counts: Callable[[], Mapping[str, int]],
    at_least: Mapping[str, int] | None = None,
    timeout_s: float = 60.0,
) -> None:
    """Wait until every stream of the recording has a sample (an episode is read back only with one of each:
    stopping after the cameras' first frames may beat a stream of the same rate on a loaded host) and the streams
    in `at_least` that many; `counts` is the recorder's or the session's per-stream count."""
    need = dict(at_least or {})

    def done() -> bool:
        now = counts()
        return bool(now) and min(now.values()) > 0 and all(now.get(s, 0) >= n for s, n in need.items())

    wait_for(done, timeout_s, what=f"a sample of every stream{f' and {need}' if need else ''}")
