"""Timing diagnostics against synthetic clocks whose drops, jitter, latency and offsets are known."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from collect.devices import StreamInfo
from collect.recorder.diagnostics import (
    SkewStats,
    StreamAccumulator,
    StreamStats,
    SyncReport,
    SyncThresholds,
    choose_reference,
    skew,
    stream_stats,
)

T0_NS = 1_700_000_000 * 10**9  # epoch-like host times, as collect.clock.now_ns() gives
MS = 1_000_000


def clock(
    n: int,
    hz: float,
    *,
    offset_ms: float = 0.0,
    latency_ms: float = 20.0,
    drop: tuple[int, ...] | set[int] = (),
    stamp_noise_ms: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(capture_ns, receive_ns, seq) of a device at `hz` with the seq numbers in `drop` never delivered."""
    rng = np.random.default_rng(seed)
    seq = np.arange(n, dtype=np.int64)
    capture = T0_NS + round(offset_ms * MS) + np.round(seq * 1e9 / hz).astype(np.int64)
    if stamp_noise_ms:
        capture = capture + np.round(rng.normal(0.0, stamp_noise_ms * MS, n)).astype(np.int64)
    keep = ~np.isin(seq, list(drop))
    capture = capture[keep]
    return capture, capture + round(latency_ms * MS), seq[keep]


def accumulator(name: str, hz: float, stamps: tuple[np.ndarray, ...], *, kind: str = "") -> StreamAccumulator:
    acc = StreamAccumulator(name, hz, kind=kind)
    for c, r, s in zip(*stamps, strict=True):
        acc.add(int(c), int(r), int(s))
    return acc


def clean_rig(seconds: float = 10.0) -> list[StreamAccumulator]:
    """The six streams of the rig with realistic small jitter and latency; nothing is wrong with them."""
    specs = [  # name, rate, kind, latency ms, offset ms
        ("front", 30.0, "image", 25.0, 0.0),
        ("wrist", 30.0, "image", 25.0, 2.0),
        ("tactile", 25.0, "image", 40.0, 7.0),
        ("arm", 100.0, "arm", 5.0, 1.0),
        ("gripper", 30.0, "gripper", 15.0, 3.0),
        ("teleop", 30.0, "teleop", 0.5, 4.0),
    ]
    return [
        accumulator(
            name,
            hz,
            clock(int(seconds * hz), hz, offset_ms=off, latency_ms=lat, stamp_noise_ms=0.5, seed=i),
            kind=kind,
        )
        for i, (name, hz, kind, lat, off) in enumerate(specs)
    ]


# --- stream_stats -------------------------------------------------------------------------------------------


def test_known_drops_are_counted_and_kept_out_of_jitter() -> None:
    drop = {10, 50, 51, 52, 200}
    stats = stream_stats("front", *clock(300, 30.0, drop=drop), 30.0)
    assert stats.count == 295
    assert stats.dropped == 5
    assert stats.counter_resets == 0
    assert stats.drop_rate == pytest.approx(5 / 300)
    # 49 -> 53 spans four periods: the largest gap.
    assert stats.max_gap_ms == pytest.approx(4 * 1e3 / 30, abs=1e-5)
    assert stats.duration_s == pytest.approx(299 / 30, abs=1e-9)
    assert stats.achieved_hz == pytest.approx(294 / (299 / 30))
    # The clock is perfect apart from the drops, so jitter only sees ns rounding.
    assert stats.jitter_ms is not None and stats.jitter_ms < 1e-5
    assert stats.jitter_p95_ms is not None and stats.jitter_p95_ms < 1e-5


def test_jitter_of_gaussian_intervals_is_recovered_within_10_percent() -> None:
    rng = np.random.default_rng(1)
    n, period_ns, std_ms = 5000, 10 * MS, 2.0
    intervals = np.round(period_ns + rng.normal(0.0, std_ms * MS, n - 1)).astype(np.int64)
    capture = T0_NS + np.concatenate([[0], np.cumsum(intervals)])
    keep = ~np.isin(np.arange(n), [100, 2000, 2001, 4000])  # gaps must not inflate the estimate
    capture, seq = capture[keep], np.arange(n)[keep]
    stats = stream_stats("arm", capture, capture + 5 * MS, seq, 100.0)
    assert stats.dropped == 4
    assert stats.jitter_ms == pytest.approx(std_ms, rel=0.10)
    # |N(0, s)| has its 95th percentile at 1.96 s.
    assert stats.jitter_p95_ms == pytest.approx(1.96 * std_ms, rel=0.10)


def test_capture_time_noise_shows_as_sqrt2_interval_jitter() -> None:
    stats = stream_stats("wrist", *clock(6000, 30.0, stamp_noise_ms=1.0, seed=2), 30.0)
    assert stats.jitter_ms == pytest.approx(np.sqrt(2.0), rel=0.10)
    assert stats.achieved_hz == pytest.approx(30.0, rel=1e-3)


def test_steady_rate_error_shows_in_rate_and_p95_not_in_std() -> None:
    stats = stream_stats("tactile", *clock(500, 20.0), 25.0)  # the device runs at 20 Hz, not the nominal 25
    assert stats.achieved_hz == pytest.approx(20.0)
    assert stats.jitter_ms is not None and stats.jitter_ms < 1e-5
    assert stats.jitter_p95_ms == pytest.approx(50.0 - 40.0, abs=1e-5)


def test_constant_latency_is_exact() -> None:
    stats = stream_stats("tactile", *clock(250, 25.0, latency_ms=37.0), 25.0)
    assert stats.latency_median_ms == 37.0
    assert stats.latency_p95_ms == 37.0
    assert stats.latency_max_ms == 37.0


def test_latency_distribution_percentiles() -> None:
    capture, _, seq = clock(2100, 30.0)
    latency_ms = 10 + np.arange(capture.size) % 21  # 10..30 ms, evenly
    stats = stream_stats("front", capture, capture + latency_ms * MS, seq, 30.0)
    assert stats.latency_median_ms == pytest.approx(20.0)
    assert stats.latency_p95_ms == pytest.approx(29.0)
    assert stats.latency_max_ms == pytest.approx(30.0)


def test_counter_reset_is_counted_apart_from_drops() -> None:
    capture, receive, _ = clock(150, 30.0)
    seq = np.concatenate([np.arange(100), np.arange(3, 53)])  # the device restarted after frame 99
    stats = stream_stats("wrist", capture, receive, seq, 30.0)
    assert stats.counter_resets == 1
    assert stats.dropped == 0  # drops across a restart are unknowable, not a huge negative gap
    # The interval across the reset is not between consecutive frames; jitter stays clean.
    assert stats.jitter_ms is not None and stats.jitter_ms < 1e-5


def test_non_monotonic_capture_times_are_counted() -> None:
    capture, receive, seq = clock(100, 30.0)
    capture[[40, 41]] = capture[[41, 40]]
    stats = stream_stats("front", capture, receive, seq, 30.0)
    assert stats.non_monotonic == 1
    assert stats.duration_s == pytest.approx(99 / 30, abs=1e-9)  # max - min is unaffected by the swap


def test_empty_stream_has_no_measurements_and_serialises() -> None:
    empty = np.array([], dtype=np.int64)
    stats = stream_stats("tactile", empty, empty, empty, 25.0)
    assert (stats.count, stats.dropped, stats.counter_resets, stats.non_monotonic) == (0, 0, 0, 0)
    assert stats.duration_s == 0.0 and stats.drop_rate == 0.0
    assert stats.achieved_hz is None and stats.latency_median_ms is None and stats.jitter_ms is None
    assert stats.max_gap_ms is None
    json.dumps(SyncReport([stats], [], []).to_dict(), allow_nan=False)


def test_one_sample_stream_has_latency_but_no_rate() -> None:
    stats = stream_stats("gripper", *clock(1, 30.0, latency_ms=12.0), 30.0)
    assert stats.count == 1 and stats.duration_s == 0.0
    assert stats.latency_median_ms == 12.0
    assert stats.achieved_hz is None and stats.jitter_ms is None and stats.max_gap_ms is None


def test_two_samples_at_one_instant_do_not_divide_by_zero() -> None:
    stats = stream_stats("arm", [T0_NS, T0_NS], [T0_NS + MS, T0_NS + MS], [0, 1], 100.0)
    assert stats.achieved_hz is None
    assert stats.jitter_ms == 0.0 and stats.jitter_p95_ms == pytest.approx(10.0)


def test_invalid_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="nominal_hz"):
        stream_stats("front", [1], [2], [0], 0.0)
    with pytest.raises(ValueError, match="one length"):
        stream_stats("front", [1, 2], [2], [0, 1], 30.0)
    with pytest.raises(ValueError, match="nominal_hz"):
        StreamAccumulator("front", -30.0)
    with pytest.raises(ValueError, match="max_drop_rate"):
        SyncThresholds(max_drop_rate=1.5)


@settings(max_examples=60, deadline=None)
@given(st.sets(st.integers(min_value=1, max_value=198), max_size=40))
def test_interior_drops_are_counted_exactly(drop: set[int]) -> None:
    stats = stream_stats("arm", *clock(200, 100.0, drop=drop), 100.0)
    assert stats.dropped == len(drop)
    assert stats.count == 200 - len(drop)
    assert stats.drop_rate == pytest.approx(len(drop) / 200)


# --- skew ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset_ms", [4.0, -7.0, 0.0])
def test_skew_median_recovers_a_constant_offset_between_same_rate_streams(offset_ms: float) -> None:
    front = clock(900, 30.0, stamp_noise_ms=0.5, seed=3)[0]
    wrist = clock(900, 30.0, offset_ms=offset_ms, stamp_noise_ms=0.5, seed=4)[0]
    k = skew("front", front, "wrist", wrist)
    assert (k.other, k.reference) == ("wrist", "front")
    assert k.median_ms == pytest.approx(offset_ms, abs=0.2)
    assert k.max_abs_ms is not None and k.max_abs_ms < abs(offset_ms) + 5.0


def test_rate_mismatch_rates_right_and_skew_bounded_by_half_reference_period() -> None:
    front_stamps, tactile_stamps = clock(300, 30.0), clock(300, 25.0, offset_ms=3.0)
    assert stream_stats("front", *front_stamps, 30.0).achieved_hz == pytest.approx(30.0, rel=1e-4)
    assert stream_stats("tactile", *tactile_stamps, 25.0).achieved_hz == pytest.approx(25.0, rel=1e-4)
    k = skew("front", front_stamps[0], "tactile", tactile_stamps[0])
    half_period_ms = 1e3 / 30 / 2
    assert k.max_abs_ms is not None and k.max_abs_ms <= half_period_ms + 1e-6
    assert k.max_abs_ms > 0.8 * half_period_ms  # the offsets sweep the whole range
    # Tactile runs 12 s, front 10 s: frames after the last front one (k * 40 + 3 > 9966.7 ms) are left out.
    assert k.count == 250


@pytest.mark.parametrize("offset_ms", [5.0, 12.0])
def test_skew_median_between_different_rates_does_not_track_clock_offset(offset_ms: float) -> None:
    """The documented caveat: at 25 Hz vs 30 Hz the offset folds into the 6.7 ms beat of the two grids."""
    front = clock(900, 30.0)[0]
    tactile = clock(750, 25.0, offset_ms=offset_ms)[0]
    k = skew("front", front, "tactile", tactile)
    # 5 tactile frames per 6 front ones: the offsets sit on a 200 ms / 30 = 6.67 ms grid; median within half.
    assert k.median_ms is not None and abs(k.median_ms) <= 200 / 30 / 2 + 1e-6
    assert abs(k.median_ms - offset_ms) > 3.0


def test_skew_ignores_samples_outside_the_reference_span_and_unsorted_reference() -> None:
    front = clock(300, 30.0)[0]
    arm = T0_NS - 2_000 * MS + np.arange(1400) * 10 * MS  # starts 2 s before the camera, ends after it
    k = skew("front", front, "arm", arm)
    assert k.max_abs_ms is not None and k.max_abs_ms <= 1e3 / 30 / 2 + 1e-6
    assert k.count == int(((arm >= front[0]) & (arm <= front[-1])).sum())
    shuffled = np.random.default_rng(5).permutation(front)
    assert skew("front", shuffled, "arm", arm) == k


def test_skew_of_empty_or_disjoint_streams_is_none() -> None:
    front = clock(30, 30.0)[0]
    assert skew("front", [], "wrist", front) == SkewStats("wrist", "front", 0, None, None, None)
    assert skew("front", front, "wrist", []).median_ms is None
    assert skew("front", front, "wrist", front + 10**10).count == 0


# --- accumulator --------------------------------------------------------------------------------------------


def test_accumulator_matches_the_pure_function_and_counts_recorder_drops() -> None:
    stamps = clock(400, 30.0, drop={7, 8}, stamp_noise_ms=1.0, seed=6)
    acc = accumulator("front", 30.0, stamps)
    for _ in range(6):
        acc.count_recorder_drop()
    assert len(acc) == 398
    stats = acc.stats()
    assert stats == stream_stats("front", *stamps, 30.0, recorder_dropped=6)
    assert stats.recorder_dropped == 6 and stats.dropped == 2
    assert stats.drop_rate == pytest.approx(8 / 400)


def test_accumulator_from_stream_info() -> None:
    acc = StreamAccumulator.from_info(StreamInfo("tactile", "image", 25.0, 320, 240))
    assert (acc.name, acc.nominal_hz, acc.kind) == ("tactile", 25.0, "image")
    assert acc.stats().count == 0


def test_accumulator_survives_stats_while_a_device_thread_adds() -> None:
    acc = StreamAccumulator("arm", 100.0)
    n = 20_000

    def device() -> None:
        for i in range(n):
            acc.add(T0_NS + i * 10 * MS, T0_NS + i * 10 * MS + 5 * MS, i)

    thread = threading.Thread(target=device)
    thread.start()
    while thread.is_alive():
        partial = acc.stats()  # would raise BufferError in the device thread if it exported a view
        assert partial.dropped == 0
    thread.join()
    assert acc.stats().count == n


# --- report -------------------------------------------------------------------------------------------------


def test_clean_rig_is_ok() -> None:
    report = SyncReport.build(clean_rig())
    assert report.ok, report.problems
    assert report.reference == "front"
    assert [s.name for s in report.streams] == ["front", "wrist", "tactile", "arm", "gripper", "teleop"]
    assert [k.other for k in report.skews] == ["wrist", "tactile", "arm", "gripper", "teleop"]
    by_name = {k.other: k for k in report.skews}
    assert by_name["wrist"].median_ms == pytest.approx(2.0, abs=0.2)
    assert report.format_table().endswith("sync OK")


def test_reference_falls_back_to_first_image_stream_then_first_stream() -> None:
    def acc(name: str, kind: str, n: int = 10) -> StreamAccumulator:
        return accumulator(name, 30.0, clock(n, 30.0), kind=kind)

    assert choose_reference([acc("arm", "arm"), acc("front", "image")]) == "front"
    assert choose_reference([acc("arm", "arm"), acc("wrist", "image")]) == "wrist"
    assert choose_reference([acc("arm", "arm"), acc("gripper", "gripper")]) == "arm"
    # A dead front camera must not blank every skew.
    assert choose_reference([acc("front", "image", 0), acc("wrist", "image")]) == "wrist"
    assert choose_reference([acc("front", "image", 0), acc("arm", "arm", 0)]) == "front"
    assert choose_reference([]) is None
    assert choose_reference([acc("wrist", "image"), acc("tactile", "image")], "tactile") == "tactile"


def test_build_with_no_or_only_empty_streams_does_not_crash() -> None:
    assert SyncReport.build([]).problems == []
    report = SyncReport.build(
        [StreamAccumulator("front", 30.0, kind="image"), StreamAccumulator("arm", 100.0)]
    )
    assert not report.ok
    assert report.reference == "front"
    assert report.skews == [SkewStats("arm", "front", 0, None, None, None)]
    assert [p.split(":")[0] for p in report.problems] == ["front", "arm"]
    assert all("no samples" in p for p in report.problems)
    table = report.format_table()
    assert "front" in table and "arm" in table


def problems_with(name: str, hz: float, stamps: tuple[np.ndarray, ...], **kw: int) -> list[str]:
    """Problems of a report holding a clean `front` camera and the stream under test."""
    front = accumulator("front", 30.0, clock(int(10 * 30.0), 30.0), kind="image")
    acc = accumulator(name, hz, stamps)
    for _ in range(kw.get("recorder_drops", 0)):
        acc.count_recorder_drop()
    return SyncReport.build([front, acc]).problems


def only_problem(problems: list[str], name: str, words: str) -> None:
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{name}:") and words in problems[0], problems


def test_rate_problem_fires_below_95_percent_and_not_above() -> None:
    only_problem(problems_with("wrist", 30.0, clock(300, 28.4)), "wrist", "below 95%")
    assert problems_with("wrist", 30.0, clock(300, 28.6)) == []


def test_drop_problem_fires_above_1_percent_and_not_below() -> None:
    only_problem(problems_with("arm", 100.0, clock(1000, 100.0, drop=set(range(100, 111)))), "arm", "1.1%")
    assert problems_with("arm", 100.0, clock(1000, 100.0, drop=set(range(100, 109)))) == []
    # Samples the recorder dropped are missing from the episode too.
    only_problem(
        problems_with("arm", 100.0, clock(1000, 100.0), recorder_drops=11), "arm", "11 by the recorder"
    )
    assert problems_with("arm", 100.0, clock(1000, 100.0), recorder_drops=9) == []


def test_latency_problem_fires_above_100_ms_and_not_below() -> None:
    only_problem(problems_with("tactile", 25.0, clock(250, 25.0, latency_ms=101.0)), "tactile", "latency p95")
    assert problems_with("tactile", 25.0, clock(250, 25.0, latency_ms=99.0)) == []
    strict = SyncThresholds(max_latency_p95_ms=50.0)
    report = SyncReport.build(
        [accumulator("tactile", 25.0, clock(250, 25.0, latency_ms=60.0))], thresholds=strict
    )
    assert len(report.problems) == 1 and "above 50 ms" in report.problems[0]


def alternating(n: int, hz: float, swing_ms: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intervals alternate period + swing, period - swing: |interval - period| is exactly `swing_ms`."""
    capture, _, seq = clock(n, hz)
    capture = capture + np.where(seq % 2 == 1, round(swing_ms * MS / 2), -round(swing_ms * MS / 2))
    return capture, capture + 20 * MS, seq


def test_jitter_problem_fires_above_a_third_of_the_period_and_not_below() -> None:
    # A third of the 33.3 ms period is 11.1 ms.
    only_problem(problems_with("gripper", 30.0, alternating(300, 30.0, 11.5)), "gripper", "jitter p95")
    assert problems_with("gripper", 30.0, alternating(300, 30.0, 10.7)) == []
    assert stream_stats("gripper", *alternating(300, 30.0, 11.5), 30.0).jitter_p95_ms == pytest.approx(11.5)


def test_non_monotonic_and_counter_reset_problems_fire() -> None:
    capture, receive, seq = clock(300, 30.0)
    capture[[100, 101]] = capture[[101, 100]]
    # The swapped pair also breaks the jitter threshold: two problems, one of them the clock going backwards.
    problems = problems_with("wrist", 30.0, (capture, receive, seq))
    assert any(p.startswith("wrist:") and "backwards 1 time" in p for p in problems), problems
    capture, receive, _ = clock(300, 30.0)
    seq = np.concatenate([np.arange(150), np.arange(150)])
    only_problem(problems_with("wrist", 30.0, (capture, receive, seq)), "wrist", "counter reset 1 time")


def test_skew_problem_fires_above_10_ms_and_not_below() -> None:
    only_problem(problems_with("wrist", 30.0, clock(300, 30.0, offset_ms=10.5)), "wrist", "+10.5 ms")
    only_problem(problems_with("wrist", 30.0, clock(300, 30.0, offset_ms=-10.5)), "wrist", "-10.5 ms")
    assert problems_with("wrist", 30.0, clock(300, 30.0, offset_ms=9.5)) == []


def test_one_sample_and_empty_streams_are_problems() -> None:
    only_problem(problems_with("teleop", 30.0, clock(1, 30.0)), "teleop", "only 1 sample")
    only_problem(problems_with("teleop", 30.0, clock(0, 30.0)), "teleop", "no samples")


def broken_rig() -> SyncReport:
    accs = clean_rig(5.0)
    accs[1] = accumulator("wrist", 30.0, clock(150, 30.0, drop={5, 6, 7}, offset_ms=12.0), kind="image")
    for _ in range(2):
        accs[1].count_recorder_drop()
    accs[2] = StreamAccumulator("tactile", 25.0, kind="image")
    return SyncReport.build(accs)


def test_to_dict_from_dict_round_trip_is_exact_through_json() -> None:
    report = broken_rig()
    assert not report.ok
    data = report.to_dict()
    text = json.dumps(data, allow_nan=False)  # what goes into the MCAP metadata record
    restored = SyncReport.from_dict(json.loads(text))
    assert restored == report
    assert restored.to_dict() == data
    assert data["ok"] is False and data["reference"] == "front"
    with pytest.raises(ValueError, match="version"):
        SyncReport.from_dict({**data, "version": 99})


def test_format_table_shows_names_numbers_and_problems() -> None:
    report = broken_rig()
    table = report.format_table()
    lines = table.splitlines()
    rows = lines[2 : 2 + len(report.streams)]
    assert len({len(line) for line in [lines[0], *rows]}) == 1  # fixed width
    for stats, row in zip(report.streams, rows, strict=True):
        assert row.startswith(stats.name)
        assert f" {stats.count} " in row
    front, wrist = report.streams[0], report.streams[1]
    assert f"{front.achieved_hz:.1f}/30" in rows[0] and " ref" in rows[0]
    assert "3+2rec" in rows[1]
    assert f"{wrist.latency_median_ms:.1f}/{wrist.latency_p95_ms:.1f}" in rows[1]
    wrist_skew = report.skews[0]
    assert wrist_skew.median_ms is not None and f"{wrist_skew.median_ms:+.1f}" in rows[1]
    assert "+12.0" in rows[1]
    assert "sync OK" not in table
    for problem in report.problems:
        assert f"  - {problem}" in lines


def test_stats_fields_are_json_plain_types() -> None:
    stats: StreamStats = SyncReport.build(clean_rig(2.0)).streams[0]
    for value in vars(stats).values():
        assert value is None or type(value) in (str, int, float)
