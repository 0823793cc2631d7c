"""Alignment onto the 30 Hz grid, on synthetic clocks with drops, jitter and a 25 Hz stream."""

import numpy as np
import pytest

from dataset.align import (
    NS,
    align_nearest,
    common_span,
    default_tolerance_ns,
    gap_report,
    interpolate,
    keep_spans,
    make_grid,
    runs,
)

T0 = 1_700_000_000 * NS


def clock(rate_hz: float, seconds: float, *, jitter_ms: float = 0.0, offset_ms: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    t = T0 + np.round(np.arange(n) * NS / rate_hz + offset_ms * 1e6 + rng.normal(0, jitter_ms * 1e6, n))
    return np.sort(t.astype(np.int64))


def test_grid_is_exact_30hz() -> None:
    grid = make_grid(T0, T0 + 2 * NS)
    assert len(grid) == 61 and grid[0] == T0 and grid[-1] == T0 + 2 * NS
    assert np.all(np.abs(np.diff(grid) - NS / 30) <= 1)
    assert len(make_grid(T0, T0 - 1)) == 0


def test_same_rate_stream_maps_one_to_one_with_jitter() -> None:
    t = clock(30, 3, jitter_ms=1.0, offset_ms=2.0)
    grid = make_grid(*common_span({"cam": t}))
    a = align_nearest(t, grid, default_tolerance_ns(30))
    assert a.valid.all() and a.repeats == 0
    assert np.all(np.abs(a.offset_ns) < 8e6)


def test_25hz_tactile_repeats_about_one_in_five_and_never_gaps() -> None:
    tactile = clock(25, 10, jitter_ms=2.0)
    grid = make_grid(T0 + NS // 10, T0 + 9 * NS)
    a = align_nearest(tactile, grid, default_tolerance_ns(25))
    assert a.valid.all()
    assert a.repeats == pytest.approx(len(grid) / 6, rel=0.15)  # 30 ticks take 25 frames per second
    assert np.max(np.abs(a.offset_ns)) <= 0.5 * NS / 25 + 6e6


def test_dropped_frames_become_reported_gaps() -> None:
    t = clock(30, 4)
    keep = np.ones(len(t), bool)
    keep[40:46] = False  # six frames lost: 200 ms
    grid = make_grid(int(t[0]), int(t[-1]))
    a = align_nearest(t[keep], grid, default_tolerance_ns(30))
    assert a.gap_ticks >= 4
    report = gap_report({"front": a.valid}, fps=30)
    assert not report.ok
    (span,) = report.gaps["front"]
    assert 40 <= span.start <= 42 and 44 <= span.stop <= 46
    assert "front" in report.describe() and "1.3" in report.describe()


@pytest.mark.parametrize("lost", [1, 2])
def test_one_or_two_lost_frames_are_bridged_by_their_neighbours(lost: int) -> None:
    t = clock(30, 4, jitter_ms=1.0)
    grid = make_grid(int(t[0]), int(t[-1]))
    keep = np.ones(len(t), bool)
    keep[50 : 50 + lost] = False
    a = align_nearest(t[keep], grid, default_tolerance_ns(30))
    assert a.gap_ticks == 0 and a.repeats == lost


def test_interpolation_of_the_100hz_arm_is_exact_for_linear_motion() -> None:
    t = clock(100, 2, jitter_ms=0.5)
    values = np.stack([(t - T0) / NS, 2.0 * (t - T0) / NS + 1.0], axis=1)
    grid = make_grid(int(t[0]), int(t[-1]))
    out, valid = interpolate(t, values, grid, default_tolerance_ns(100))
    assert valid.all()
    expect = np.stack([(grid - T0) / NS, 2.0 * (grid - T0) / NS + 1.0], axis=1)
    np.testing.assert_allclose(out, expect, atol=1e-9)


def test_interpolation_refuses_to_bridge_a_long_gap() -> None:
    t = clock(100, 2)
    t = np.concatenate([t[:80], t[120:]])  # 400 ms missing
    grid = make_grid(int(t[0]), int(t[-1]))
    _, valid = interpolate(t, np.zeros((len(t), 1)), grid, default_tolerance_ns(100))
    bad = runs(~valid)
    assert len(bad) == 1 and 8 <= len(bad[0]) <= 13


def test_common_span_and_empty_streams() -> None:
    a, b = clock(30, 2, offset_ms=100), clock(25, 2)
    start, end = common_span({"a": a, "b": b})
    assert start == a[0] and end == b[-1]
    with pytest.raises(ValueError, match="tactile"):
        common_span({"a": a, "tactile": np.zeros(0, np.int64)})


def test_unsorted_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="sorted"):
        align_nearest(np.array([3, 1, 2]), np.array([1, 2]), 10)


def test_keep_spans_policy() -> None:
    valid = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 1], bool)
    assert [(s.start, s.stop) for s in keep_spans(valid, min_ticks=3)] == [(0, 3), (4, 8)]
    assert [(s.start, s.stop) for s in keep_spans(valid, min_ticks=4)] == [(4, 8)]
