"""The host clock and fixed-rate scheduling.

`now_ns()` is monotonic (it never jumps when NTP steps the wall clock) yet reads as Unix-epoch nanoseconds, so
MCAP timestamps display as dates in Foxglove and still subtract cleanly. Every stamp in the project uses it.
"""

from __future__ import annotations

import threading
import time

_EPOCH_OFFSET_NS = time.time_ns() - time.monotonic_ns()


def now_ns() -> int:
    """Host time in ns since the Unix epoch, advancing monotonically."""
    return time.monotonic_ns() + _EPOCH_OFFSET_NS


def sleep_until_ns(deadline_ns: int, stop: threading.Event | None = None) -> bool:
    """Sleep until `deadline_ns` on `now_ns()`'s clock. Returns False if `stop` was set meanwhile."""
    remaining = (deadline_ns - now_ns()) / 1e9
    if remaining <= 0:
        return not (stop is not None and stop.is_set())
    if stop is None:
        time.sleep(remaining)
        return True
    return not stop.wait(remaining)


class Ticker:
    """Absolute-deadline schedule t0 + k * period: lateness in one tick does not shift the ones after it.

    When a tick is missed by more than a whole period the schedule skips ahead (counted in `missed`) instead of
    firing a burst of catch-up ticks.
    """

    def __init__(self, rate_hz: float, *, start_ns: int | None = None) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.period_ns = round(1e9 / rate_hz)
        self.t0_ns = now_ns() if start_ns is None else start_ns
        self.k = 0
        self.missed = 0

    def next_deadline_ns(self) -> int:
        """Advance to the next deadline and return it (skipping those already more than a period late)."""
        self.k += 1
        deadline = self.t0_ns + self.k * self.period_ns
        late = now_ns() - deadline
        if late > self.period_ns:
            skip = late // self.period_ns
            self.k += skip
            self.missed += skip
            deadline = self.t0_ns + self.k * self.period_ns
        return deadline

    def wait(self, stop: threading.Event | None = None) -> bool:
        """Sleep until the next deadline. Returns False when `stop` is set."""
        return sleep_until_ns(self.next_deadline_ns(), stop)


class ClockMapper:
    """Maps a device clock onto the host clock from (device time, host receive time) pairs.

    Transport latency is positive and varies, so the smallest `receive - device` seen is the tightest bound on
    the clock offset (the sample that travelled fastest). The bound is tracked with a slow upward leak so that
    drift between the two clocks is followed rather than frozen at the first minimum. `min_latency_ns` is the
    transport latency no sample can beat (known from the device), subtracted so that capture times are not
    biased late by it.
    """

    def __init__(self, *, min_latency_ns: int = 0, leak_ns_per_s: float = 20_000.0) -> None:
        self._min_latency_ns = min_latency_ns
        self._offset_ns: int | None = None
        self._last_receive_ns = 0
        self._leak = leak_ns_per_s

    def to_host(self, device_ns: int, receive_ns: int) -> int:
        observed = receive_ns - device_ns
        if self._offset_ns is None:
            self._offset_ns = observed
        else:
            elapsed_s = max(0, receive_ns - self._last_receive_ns) / 1e9
            leaked = self._offset_ns + int(self._leak * elapsed_s)
            self._offset_ns = min(observed, leaked)
        self._last_receive_ns = receive_ns
        return device_ns + self._offset_ns - self._min_latency_ns
