"""Live health of every stream while the rig runs (recording or not): rate, drops, latency, over a window.

A rig subscriber: `add` runs on the device threads and only appends under a lock; `snapshot` summarises the
last `window_s` seconds for the app's status panel.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from collect.clock import now_ns
from collect.devices import Sample, StreamInfo


@dataclass(frozen=True)
class StreamHealth:
    name: str
    kind: str
    nominal_hz: float
    rate_hz: float  # samples per second over the window
    dropped: int  # frames the device skipped (sequence gaps), since the monitor started
    latency_ms: float | None  # median receive - capture over the window
    age_s: float | None  # since the last sample; None before the first

    @property
    def ok(self) -> bool:
        return self.age_s is not None and self.age_s < 1.0 and self.rate_hz >= 0.8 * self.nominal_hz


class RigMonitor:
    def __init__(self, streams: list[StreamInfo], *, window_s: float = 2.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self._info = {s.name: s for s in streams}
        self._samples: dict[str, deque[tuple[int, int]]] = {s.name: deque() for s in streams}
        self._last_seq: dict[str, int] = {}
        self._dropped = dict.fromkeys(self._info, 0)
        self._lock = threading.Lock()

    def add(self, stream: str, sample: Sample) -> None:
        samples = self._samples.get(stream)
        if samples is None:
            return
        s = sample.stamp
        with self._lock:
            samples.append((s.receive_ns, s.receive_ns - s.capture_ns))
            last = self._last_seq.get(stream)
            if last is not None and s.seq > last + 1:
                self._dropped[stream] += s.seq - last - 1
            self._last_seq[stream] = s.seq
            horizon = s.receive_ns - self.window_ns
            while samples and samples[0][0] < horizon:
                samples.popleft()

    def snapshot(self) -> list[StreamHealth]:
        now = now_ns()
        out = []
        with self._lock:
            for name, info in self._info.items():
                recent = [x for x in self._samples[name] if x[0] >= now - self.window_ns]
                last = self._samples[name][-1][0] if self._samples[name] else None
                out.append(
                    StreamHealth(
                        name=name,
                        kind=info.kind,
                        nominal_hz=info.rate_hz,
                        rate_hz=len(recent) / (self.window_ns / 1e9),
                        dropped=self._dropped[name],
                        latency_ms=float(np.median([lat for _, lat in recent])) / 1e6 if recent else None,
                        age_s=None if last is None else (now - last) / 1e9,
                    )
                )
        return out
