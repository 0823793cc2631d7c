"""Waiting in tests for something a session's threads make true."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol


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
