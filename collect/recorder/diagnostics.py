"""End-of-episode timing diagnostics: achieved rates, drops, latency, jitter and cross-stream skew.

Every sample carries a `Stamp` (capture time on the host clock, receive time, device frame counter). A
`StreamAccumulator` per stream collects those three numbers while recording; at the end of the episode
`SyncReport.build` turns them into per-stream `StreamStats`, the offset of every stream to a reference
camera (`SkewStats`) and a list of operator-readable problems. `vtam record` prints
`SyncReport.format_table()` and the episode stores `json.dumps(report.to_dict())` in an MCAP metadata
record, so a dataset can be curated on it later (`SyncReport.from_dict`).

The statistics themselves are pure functions over integer-nanosecond arrays (`stream_stats`, `skew`) so they
are tested with synthetic clocks and can be rerun offline on the stamps read back from an episode.

Rates are measured from capture times, never from the loop's schedule: a recorder that claims the nominal
rate while the device ran slower is exactly what this module is here to catch.
"""

from __future__ import annotations

import dataclasses
import threading
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from collect.devices import StreamInfo

IntArray = npt.NDArray[np.int64]

# Bumped when a field of the stored JSON changes meaning, so curation code can tell old episodes apart.
REPORT_VERSION = 1


@dataclass(frozen=True)
class StreamStats:
    """Timing summary of one stream over one episode.

    Measurements that need more samples than the stream has are None: latency with no samples; achieved rate,
    jitter and max gap with fewer than two. Counts are then 0 and `duration_s` is 0.0, so the record always
    serialises to JSON without NaN.
    """

    name: str  # stream name in the episode file, e.g. "front", "tactile", "arm"
    nominal_hz: float  # the rate the device was configured for
    count: int  # samples the driver delivered (including any the recorder then had to drop)
    duration_s: float  # span of capture times, max - min (last - first when monotonic); 0.0 below 2 samples
    achieved_hz: float | None  # (count - 1) / duration_s, from capture times; None below 2 samples
    dropped: int  # samples lost upstream: the sum of (gap - 1) over forward seq gaps
    counter_resets: int  # times seq failed to advance (went back or repeated): a device restart
    recorder_dropped: int  # delivered samples the recorder could not keep (its queue was full)
    drop_rate: float  # (dropped + recorder_dropped) / (count + dropped): share missing from the episode
    latency_median_ms: float | None  # median of receive - capture; None without samples
    latency_p95_ms: float | None  # 95th percentile of receive - capture
    latency_max_ms: float | None  # largest receive - capture
    # Standard deviation of the capture interval minus the nominal period, over intervals between
    # consecutive seq numbers (drops excluded). Subtracting the period only moves the mean, so a steady rate
    # error does not show here (it does in achieved_hz and jitter_p95_ms). Capture-time noise of std s
    # gives about s * sqrt(2).
    jitter_ms: float | None
    jitter_p95_ms: float | None  # 95th percentile of |interval - period| over the same intervals
    max_gap_ms: float | None  # largest capture interval, drops included
    non_monotonic: int  # times a capture time was earlier than the one before it

    @property
    def period_ms(self) -> float:
        """The nominal sample period in milliseconds."""
        return 1e3 / self.nominal_hz


@dataclass(frozen=True)
class SkewStats:
    """Signed offset from each capture time of `other` to the nearest capture time of `reference`.

    Positive means `other` was captured after the reference frame it would be matched with. Only samples of
    `other` inside the reference's time span count: one captured before the reference started would measure
    start-up order, not timing. The values are None when no sample overlaps.

    By construction no offset exceeds half the reference's local frame interval, so `max_abs_ms` is close
    to half a period for any two streams that are not captured in lockstep. What the median means depends on
    the pair: for streams at the same rate captured together (hardware-synced cameras) a constant clock
    error shows up as a median shift, and for free-running streams at the same rate the median is their
    phase. For streams at different rates (tactile 25 Hz or arm 100 Hz against a 30 Hz camera) the offsets
    sweep across +-half a period and the median no longer measures a clock error: it is the offset folded
    into the beat of the two grids (steps of 6.7 ms for exactly 25 and 30 Hz), and it wanders as the clocks
    drift. There `p95_abs_ms` is what matters: the alignment error nearest-frame matching would incur.
    """

    other: str  # the stream being compared
    reference: str  # the stream it is compared against
    count: int  # samples of `other` inside the reference's time span, the ones summarised
    median_ms: float | None  # median signed offset
    p95_abs_ms: float | None  # 95th percentile of |offset|
    max_abs_ms: float | None  # largest |offset|


@dataclass(frozen=True)
class SyncThresholds:
    """When a stream's timing becomes a problem worth telling the operator about."""

    min_rate_fraction: float = 0.95  # achieved rate below this fraction of nominal
    max_drop_rate: float = 0.01  # share of samples missing from the episode above this
    max_latency_p95_ms: float = 100.0  # receive - capture, 95th percentile above this
    max_jitter_p95_fraction: float = 1 / 3  # jitter_p95_ms above this fraction of the nominal period
    max_abs_skew_median_ms: float = 10.0  # |median offset to the reference| above this

    def __post_init__(self) -> None:
        if not 0.0 < self.min_rate_fraction <= 1.0:
            raise ValueError(f"min_rate_fraction must be in (0, 1], got {self.min_rate_fraction}")
        if not 0.0 <= self.max_drop_rate < 1.0:
            raise ValueError(f"max_drop_rate must be in [0, 1), got {self.max_drop_rate}")
        for name in ("max_latency_p95_ms", "max_jitter_p95_fraction", "max_abs_skew_median_ms"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


def _check_rate(name: str, nominal_hz: float) -> None:
    if not nominal_hz > 0:  # also rejects NaN
        raise ValueError(f"stream {name!r}: nominal_hz must be positive, got {nominal_hz}")


def _ms(values_ns: npt.NDArray[np.float64], q: float | None = None) -> float:
    """Median (q=50), percentile q or maximum (q=None) of nanosecond values, in ms, as a plain float."""
    if q is None:
        return float(values_ns.max()) / 1e6
    return float(np.percentile(values_ns, q)) / 1e6


def stream_stats(
    name: str,
    capture_ns: npt.ArrayLike,
    receive_ns: npt.ArrayLike,
    seq: npt.ArrayLike,
    nominal_hz: float,
    *,
    recorder_dropped: int = 0,
) -> StreamStats:
    """Summarise one stream from its stamps, given in arrival order (integer nanoseconds, device counters).

    Raises ValueError when the three arrays differ in length or `nominal_hz` is not positive.
    """
    _check_rate(name, nominal_hz)
    capture = np.asarray(capture_ns, dtype=np.int64)
    receive = np.asarray(receive_ns, dtype=np.int64)
    counters = np.asarray(seq, dtype=np.int64)
    if not capture.shape == receive.shape == counters.shape or capture.ndim != 1:
        raise ValueError(
            f"stream {name!r}: capture_ns, receive_ns and seq must be 1-D and of one length, "
            f"got shapes {capture.shape}, {receive.shape}, {counters.shape}"
        )
    if recorder_dropped < 0:
        raise ValueError(f"stream {name!r}: recorder_dropped must be >= 0, got {recorder_dropped}")
    count = int(capture.size)
    period_ns = 1e9 / nominal_hz

    steps = np.diff(counters)
    dropped = int((steps[steps > 1] - 1).sum())
    counter_resets = int((steps <= 0).sum())
    expected = count + dropped
    drop_rate = (dropped + recorder_dropped) / expected if expected else 0.0

    latency_median_ms = latency_p95_ms = latency_max_ms = None
    if count:
        latency = (receive - capture).astype(np.float64)
        latency_median_ms, latency_p95_ms, latency_max_ms = _ms(latency, 50), _ms(latency, 95), _ms(latency)

    duration_s = 0.0
    achieved_hz = jitter_ms = jitter_p95_ms = max_gap_ms = None
    non_monotonic = 0
    if count >= 2:
        span_ns = int(capture.max() - capture.min())
        duration_s = span_ns / 1e9
        achieved_hz = (count - 1) / duration_s if span_ns > 0 else None
        intervals = np.diff(capture)
        non_monotonic = int((intervals < 0).sum())
        max_gap_ms = float(intervals.max()) / 1e6
        # Intervals across a drop are a multiple of the period by design; they are counted in `dropped`, and
        # folding them into jitter would report every drop twice.
        error = intervals[steps == 1].astype(np.float64) - period_ns
        if error.size:
            jitter_ms = float(error.std()) / 1e6
            jitter_p95_ms = _ms(np.abs(error), 95)

    return StreamStats(
        name=name,
        nominal_hz=float(nominal_hz),
        count=count,
        duration_s=duration_s,
        achieved_hz=achieved_hz,
        dropped=dropped,
        counter_resets=counter_resets,
        recorder_dropped=int(recorder_dropped),
        drop_rate=drop_rate,
        latency_median_ms=latency_median_ms,
        latency_p95_ms=latency_p95_ms,
        latency_max_ms=latency_max_ms,
        jitter_ms=jitter_ms,
        jitter_p95_ms=jitter_p95_ms,
        max_gap_ms=max_gap_ms,
        non_monotonic=non_monotonic,
    )


def skew(
    reference_name: str,
    reference_capture_ns: npt.ArrayLike,
    other_name: str,
    other_capture_ns: npt.ArrayLike,
) -> SkewStats:
    """Offsets from each capture time of `other` to the nearest one of `reference` (see `SkewStats`)."""
    # searchsorted needs a sorted reference; a glitching clock must not make it silently wrong.
    ref = np.sort(np.asarray(reference_capture_ns, dtype=np.int64))
    other = np.asarray(other_capture_ns, dtype=np.int64)
    if ref.size and other.size:
        other = other[(other >= ref[0]) & (other <= ref[-1])]
    if not ref.size or not other.size:
        return SkewStats(other_name, reference_name, 0, None, None, None)
    right = np.searchsorted(ref, other)  # ref[right - 1] < t <= ref[right]
    left = np.maximum(right - 1, 0)
    right = np.minimum(right, ref.size - 1)
    to_left, to_right = other - ref[left], other - ref[right]
    offsets = np.where(np.abs(to_left) <= np.abs(to_right), to_left, to_right).astype(np.float64)
    magnitude = np.abs(offsets)
    return SkewStats(
        other=other_name,
        reference=reference_name,
        count=int(offsets.size),
        median_ms=_ms(offsets, 50),
        p95_abs_ms=_ms(magnitude, 95),
        max_abs_ms=_ms(magnitude),
    )


class StreamAccumulator:
    """Collects the stamps of one stream while recording; `stats()` summarises them.

    Call `add` for every sample the driver delivers, before the recorder queues it, so the device's timing is
    measured apart from the recorder's; call `count_recorder_drop` as well when the queue refuses it.
    `add` is called from the device's thread at up to ~100 Hz for up to an hour: it appends to three
    `array('q')` (24 bytes a sample, ~9 MB for an hour at 100 Hz) under an uncontended lock, which keeps the
    three arrays the same length when `stats()` reads them from another thread.
    """

    def __init__(self, name: str, nominal_hz: float, *, kind: str = "") -> None:
        """`kind` is the stream's `StreamInfo.kind`; "image" makes it eligible as the skew reference."""
        _check_rate(name, nominal_hz)
        self.name = name
        self.nominal_hz = float(nominal_hz)
        self.kind = kind
        self._capture = array("q")
        self._receive = array("q")
        self._seq = array("q")
        self._recorder_dropped = 0
        self._lock = threading.RLock()  # re-entrant: stats() snapshots through arrays()

    @classmethod
    def from_info(cls, info: StreamInfo) -> StreamAccumulator:
        """An accumulator for a stream a device announced."""
        return cls(info.name, info.rate_hz, kind=info.kind)

    def add(self, capture_ns: int, receive_ns: int, seq: int) -> None:
        """Record one delivered sample's stamp."""
        with self._lock:
            self._capture.append(capture_ns)
            self._receive.append(receive_ns)
            self._seq.append(seq)

    def count_recorder_drop(self) -> None:
        """Count a sample the recorder had to discard (queue full) after it was `add`-ed."""
        with self._lock:
            self._recorder_dropped += 1

    def __len__(self) -> int:
        return len(self._capture)

    def arrays(self) -> tuple[IntArray, IntArray, IntArray]:
        """Copies of (capture_ns, receive_ns, seq) so far, safe to use while `add` keeps running."""
        with self._lock:
            # Copy under the lock: a numpy view would export the buffer and make the next append fail.
            return (
                np.array(self._capture, dtype=np.int64),
                np.array(self._receive, dtype=np.int64),
                np.array(self._seq, dtype=np.int64),
            )

    def stats(self) -> StreamStats:
        """Summarise the stream so far."""
        with self._lock:  # one snapshot: the drop count must not run ahead of the stamps it refers to
            capture, receive, seq = self.arrays()
            recorder_dropped = self._recorder_dropped
        return stream_stats(
            self.name, capture, receive, seq, self.nominal_hz, recorder_dropped=recorder_dropped
        )


def choose_reference(accumulators: Sequence[StreamAccumulator], preferred: str = "front") -> str | None:
    """The stream to measure skew against: `preferred`, else the first image stream, else the first stream.

    Streams with samples win over empty ones at each step, so one dead camera does not blank every skew.
    None when there are no streams.
    """
    candidates = [a for a in accumulators if len(a)] or list(accumulators)
    for pick in (
        [a for a in candidates if a.name == preferred],
        [a for a in candidates if a.kind == "image"],
        candidates,
    ):
        if pick:
            return pick[0].name
    return None


def find_problems(
    streams: Sequence[StreamStats], skews: Sequence[SkewStats], thresholds: SyncThresholds
) -> list[str]:
    """Operator-readable warnings for the streams and skews that break `thresholds`, in stream order."""
    problems: list[str] = []
    skew_by_name = {s.other: s for s in skews}
    t = thresholds
    for s in streams:
        if s.count == 0:
            problems.append(
                f"{s.name}: no samples recorded; check that the device is connected and streaming"
            )
            continue
        if s.count == 1:
            problems.append(f"{s.name}: only 1 sample recorded; the stream stalled right after it started")
        if s.achieved_hz is not None and s.achieved_hz < t.min_rate_fraction * s.nominal_hz:
            problems.append(
                f"{s.name}: achieved {s.achieved_hz:.1f} Hz, below {t.min_rate_fraction:.0%} of the nominal "
                f"{s.nominal_hz:g} Hz; the device or the host could not keep up"
            )
        if s.drop_rate > t.max_drop_rate:
            problems.append(
                f"{s.name}: {s.drop_rate:.1%} of samples missing ({s.dropped} dropped upstream, "
                f"{s.recorder_dropped} by the recorder), above {t.max_drop_rate:.1%}"
            )
        if s.counter_resets:
            problems.append(
                f"{s.name}: frame counter reset {s.counter_resets} time(s); the device restarted mid-episode"
            )
        if s.latency_p95_ms is not None and s.latency_p95_ms > t.max_latency_p95_ms:
            problems.append(
                f"{s.name}: latency p95 {s.latency_p95_ms:.1f} ms, above {t.max_latency_p95_ms:g} ms; "
                "the host is overloaded or the link is congested"
            )
        jitter_limit_ms = t.max_jitter_p95_fraction * s.period_ms
        if s.jitter_p95_ms is not None and s.jitter_p95_ms > jitter_limit_ms:
            problems.append(
                f"{s.name}: interval jitter p95 {s.jitter_p95_ms:.1f} ms, above {jitter_limit_ms:.1f} ms "
                f"({t.max_jitter_p95_fraction:.2g} of the {s.period_ms:.1f} ms period)"
            )
        if s.non_monotonic:
            problems.append(
                f"{s.name}: capture time went backwards {s.non_monotonic} time(s); "
                "the device-to-host clock mapping jumped"
            )
        k = skew_by_name.get(s.name)
        if k is not None and k.median_ms is not None and abs(k.median_ms) > t.max_abs_skew_median_ms:
            problems.append(
                f"{s.name}: median offset to {k.reference} is {k.median_ms:+.1f} ms, above "
                f"{t.max_abs_skew_median_ms:g} ms; the streams are captured out of step "
                "(check the clock mapping or the sync cable)"
            )
    return problems


@dataclass(frozen=True)
class SyncReport:
    """Timing of every stream of an episode, their offsets to a reference stream, and what looks wrong."""

    streams: list[StreamStats]  # one per stream, in the order the recorder lists them
    skews: list[SkewStats]  # every other stream against `reference`
    problems: list[str]  # operator-readable warnings; empty when the episode's timing is fine
    reference: str | None = None  # the stream the skews are measured against; None without streams
    thresholds: SyncThresholds = field(default_factory=SyncThresholds)  # what `problems` was judged by

    @property
    def ok(self) -> bool:
        """True when no threshold was broken."""
        return not self.problems

    @classmethod
    def build(
        cls,
        accumulators: Sequence[StreamAccumulator],
        reference: str = "front",
        *,
        thresholds: SyncThresholds | None = None,
    ) -> SyncReport:
        """Summarise the accumulators of one episode, measuring skew against `reference` (see
        `choose_reference` for the fallback when that stream is missing or empty)."""
        thresholds = SyncThresholds() if thresholds is None else thresholds
        streams = [a.stats() for a in accumulators]
        chosen = choose_reference(accumulators, reference)
        skews: list[SkewStats] = []
        if chosen is not None:
            ref_capture = next(a for a in accumulators if a.name == chosen).arrays()[0]
            skews = [
                skew(chosen, ref_capture, a.name, a.arrays()[0]) for a in accumulators if a.name != chosen
            ]
        return cls(streams, skews, find_problems(streams, skews, thresholds), chosen, thresholds)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-safe dict (plain str/int/float/None/list/dict, no NaN); `from_dict` restores it exactly."""
        return {
            "version": REPORT_VERSION,
            "reference": self.reference,
            "ok": self.ok,  # derived, kept for people reading the raw metadata
            "streams": [dataclasses.asdict(s) for s in self.streams],
            "skews": [dataclasses.asdict(s) for s in self.skews],
            "problems": list(self.problems),
            "thresholds": dataclasses.asdict(self.thresholds),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SyncReport:
        """Rebuild a report from `to_dict()` output (e.g. parsed from an episode's metadata)."""
        version = data.get("version")
        if version != REPORT_VERSION:
            raise ValueError(f"sync report version {version!r} is not supported (expected {REPORT_VERSION})")
        return cls(
            streams=[StreamStats(**s) for s in data["streams"]],
            skews=[SkewStats(**s) for s in data["skews"]],
            problems=list(data["problems"]),
            reference=data["reference"],
            thresholds=SyncThresholds(**data["thresholds"]),
        )

    def format_table(self) -> str:
        """A fixed-width table of the episode's timing, then its problems or "sync OK"."""
        skew_by_name = {s.other: s for s in self.skews}
        header = (
            f"{'stream':<10} {'n':>7} {'rate/nominal Hz':>16} {'drops':>14} "
            f"{'latency med/p95 ms':>19} {'jitter ms':>10} {'skew med/p95 ms':>16}"
        )
        lines = [header, "-" * len(header)]
        for s in self.streams:
            rate = f"{_num(s.achieved_hz)}/{s.nominal_hz:g}"
            drops = f"{s.dropped}" + (f"+{s.recorder_dropped}rec" if s.recorder_dropped else "")
            drops += f" {s.drop_rate:.1%}"
            latency = f"{_num(s.latency_median_ms)}/{_num(s.latency_p95_ms)}"
            if s.name == self.reference:
                skew_text = "ref"
            elif (k := skew_by_name.get(s.name)) is not None and k.median_ms is not None:
                skew_text = f"{k.median_ms:+.1f}/{_num(k.p95_abs_ms)}"
            else:
                skew_text = "-"
            lines.append(
                f"{s.name:<10} {s.count:>7} {rate:>16} {drops:>14} {latency:>19} "
                f"{_num(s.jitter_ms, 2):>10} {skew_text:>16}"
            )
        if self.ok:
            lines.append("sync OK")
        else:
            lines.append(f"{len(self.problems)} problem(s):")
            lines.extend(f"  - {p}" for p in self.problems)
        return "\n".join(lines)


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
