"""Waiting in tests for something a session's threads make true."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol


class Ticks(Protocol):
    def tick(self) -> None: ...


def wait_for(predicate: Callable[[], object], timeout_s: float = 10.0, *, tick: Ticks | None = None) -> None:
    """Poll `predicate` until it is true (ticking `tick`, a RecordSession, between polls, as the app's loop
    does); fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if tick is not None:
            tick.tick()
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError("condition not reached in time")
