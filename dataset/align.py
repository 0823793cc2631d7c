"""Resampling every stream of an episode onto one 30 Hz grid: pure functions over timestamp arrays.

All times are integer nanoseconds of device capture time mapped onto the host clock (the MCAP publish_time).
The grid spans the interval every required stream covers; each grid tick takes, per stream,

* the nearest sample within a tolerance (images, the tactile stream, commands), or
* a linear interpolation between the samples around it when both are within the tolerance (the 100 Hz arm
  state, which is smooth and denser than the grid).

A tick with no sample within the tolerance is a gap. Gaps are reported per stream as spans, and the caller
decides, by policy, to drop the episode or keep the spans between gaps; nothing is filled silently.

The tactile stream runs at ~25 Hz, not 30: on the 30 Hz grid roughly one tactile frame in five is used by two
consecutive ticks. That is expected and counted (`repeats`), not a gap: its tolerance is set from its own
period, and with no drops a tick is never further than half a tactile period (+ jitter) from its frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NS = 1_000_000_000


def default_tolerance_ns(rate_hz: float, *, grid_hz: float = 30.0, jitter_ns: int = 5_000_000) -> int:
    """One period of the slower of the stream and the grid, plus jitter.

    A tick may take a sample up to about one frame away: a single dropped frame (even two in a row) is
    bridged by its neighbour, as every recorder of this kind does, while a longer loss is a gap.
    """
    return int(NS / min(rate_hz, grid_hz)) + jitter_ns


def make_grid(start_ns: int, end_ns: int, fps: float = 30.0) -> np.ndarray:
    """Ticks start_ns + k / fps for every k with tick <= end_ns (int64 ns); empty if end < start."""
    if end_ns < start_ns:
        return np.zeros(0, dtype=np.int64)
    period = NS / fps
    count = int(np.floor((end_ns - start_ns) / period + 1e-9)) + 1
    return start_ns + np.round(np.arange(count) * period).astype(np.int64)


def common_span(times: dict[str, np.ndarray]) -> tuple[int, int]:
    """The interval every stream covers: (latest first sample, earliest last sample)."""
    if not times or any(len(t) == 0 for t in times.values()):
        empty = [name for name, t in times.items() if len(t) == 0]
        raise ValueError(f"no samples in stream(s) {', '.join(empty) or '(none given)'}")
    return max(int(t.min()) for t in times.values()), min(int(t.max()) for t in times.values())


@dataclass(frozen=True)
class Alignment:
    """Which sample each grid tick takes from one stream."""

    index: np.ndarray  # (M,) int64 index into the stream's samples (nearest), -1 where the tick is a gap
    offset_ns: np.ndarray  # (M,) int64 sample time minus tick time (nearest sample)
    valid: np.ndarray  # (M,) bool
    tolerance_ns: int
    repeats: int = 0  # ticks that reuse the sample of the previous tick (expected for slower streams)
    unused: int = 0  # samples inside the grid span that no tick took (expected for faster streams)

    @property
    def gap_ticks(self) -> int:
        return int((~self.valid).sum())


def align_nearest(sample_ns: np.ndarray, grid_ns: np.ndarray, tolerance_ns: int) -> Alignment:
    """For each tick, the nearest sample (ties go to the earlier one), valid when within `tolerance_ns`."""
    t = np.asarray(sample_ns, dtype=np.int64)
    if len(t) and np.any(np.diff(t) < 0):
        raise ValueError("sample times must be sorted (sort the stream by capture time first)")
    grid = np.asarray(grid_ns, dtype=np.int64)
    if len(t) == 0:
        none = np.full(len(grid), -1, dtype=np.int64)
        return Alignment(none, np.zeros(len(grid), np.int64), np.zeros(len(grid), bool), tolerance_ns)
    right = np.clip(np.searchsorted(t, grid, side="left"), 0, len(t) - 1)
    left = np.clip(right - 1, 0, len(t) - 1)
    take_left = np.abs(t[left] - grid) <= np.abs(t[right] - grid)
    index = np.where(take_left, left, right)
    offset = t[index] - grid
    valid = np.abs(offset) <= tolerance_ns
    index = np.where(valid, index, -1)
    taken = index[valid]
    repeats = int(np.sum(taken[1:] == taken[:-1])) if len(taken) > 1 else 0
    inside = (t >= grid[0]) & (t <= grid[-1]) if len(grid) else np.zeros(len(t), bool)
    unused = int(inside.sum() - len(np.unique(taken[(taken >= 0)]))) if len(grid) else 0
    return Alignment(index, offset, valid, tolerance_ns, repeats=repeats, unused=max(0, unused))


def interpolate(
    sample_ns: np.ndarray, values: np.ndarray, grid_ns: np.ndarray, tolerance_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of `values` (N, D) at the ticks; a tick is valid when the samples on both sides
    are within `tolerance_ns` of it (or one sample lands on it exactly). Returns (values (M, D), valid (M,))."""
    t = np.asarray(sample_ns, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2 or len(v) != len(t):
        raise ValueError(f"values must be (N, D) with N = {len(t)} samples, got {v.shape}")
    grid = np.asarray(grid_ns, dtype=np.int64)
    if len(t) == 0:
        return np.zeros((len(grid), v.shape[1])), np.zeros(len(grid), bool)
    if np.any(np.diff(t) < 0):
        raise ValueError("sample times must be sorted (sort the stream by capture time first)")
    right = np.clip(np.searchsorted(t, grid, side="left"), 0, len(t) - 1)
    left = np.clip(right - 1, 0, len(t) - 1)
    exact = t[right] == grid
    left = np.where(exact, right, left)
    span = (t[right] - t[left]).astype(np.float64)
    w = np.where(span > 0, (grid - t[left]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    out: np.ndarray = (1 - w) * v[left] + w * v[right]
    near = (np.abs(t[left] - grid) <= tolerance_ns) & (np.abs(t[right] - grid) <= tolerance_ns)
    valid = exact | (near & (t[left] <= grid) & (t[right] >= grid))
    return out, valid


@dataclass(frozen=True)
class Span:
    """A run of grid ticks [start, stop)."""

    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


def runs(mask: np.ndarray) -> list[Span]:
    """The maximal runs of True in `mask`, as tick spans."""
    m = np.asarray(mask, dtype=bool)
    if len(m) == 0:
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[False], m, [False]]).astype(np.int8)))
    return [Span(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


@dataclass
class GapReport:
    """Per-stream gaps of one episode on the grid, in words for the operator and in numbers for the index."""

    ticks: int
    fps: float
    gaps: dict[str, list[Span]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not any(self.gaps.values())

    def describe(self) -> str:
        if self.ok:
            return "no gaps"
        parts = []
        for stream, spans in self.gaps.items():
            if spans:
                secs = ", ".join(f"{s.start / self.fps:.2f}-{s.stop / self.fps:.2f} s" for s in spans[:5])
                more = f" and {len(spans) - 5} more" if len(spans) > 5 else ""
                parts.append(f"{stream}: {sum(len(s) for s in spans)} ticks missing at {secs}{more}")
        return "; ".join(parts)


def gap_report(valid: dict[str, np.ndarray], fps: float) -> GapReport:
    """Collect the gap spans (runs of invalid ticks) of every stream."""
    ticks = len(next(iter(valid.values()))) if valid else 0
    return GapReport(ticks, fps, {name: runs(~np.asarray(v, bool)) for name, v in valid.items()})


def keep_spans(valid_all: np.ndarray, *, min_ticks: int) -> list[Span]:
    """The runs where every stream is valid and that are at least `min_ticks` long (the drop-span policy)."""
    return [s for s in runs(valid_all) if len(s) >= min_ticks]
