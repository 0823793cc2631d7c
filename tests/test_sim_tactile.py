"""The GelSight Mini simulator: image format, noise-only rest frames, marker motion that flow code can see."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from collect.sim.state import TactileContact
from collect.sim.tactile import MARKER_COLS, MARKER_ROWS, GelSightRenderer

PRESS = TactileContact(depth_mm=1.0, shear_mm=(0.0, 0.0), center=(0.5, 0.5), radius=0.15)


@pytest.fixture(scope="module")
def renderer() -> GelSightRenderer:
    return GelSightRenderer(seed=3)


def _radial(renderer: GelSightRenderer, contact: TactileContact, displaced: np.ndarray) -> np.ndarray:
    """Outward component of each marker's displacement from its rest position, px."""
    centre = np.array([contact.center[0] * renderer.width, contact.center[1] * renderer.height])
    outward = renderer.rest_positions - centre
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    return np.sum((displaced - renderer.rest_positions) * outward, axis=1)


def _detect_markers(rgb: np.ndarray) -> np.ndarray:
    """Dark-dot centroids (N, 2) px: threshold against a local background, darkness-weighted centroids."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    # A closing wider than a dot removes the dots and leaves the lit gel (and contact shading) behind.
    background = cv2.morphologyEx(gray, cv2.MORPH_CLOSE, np.ones((15, 15), np.uint8))
    darkness = np.clip(1.0 - gray / np.maximum(background, 1.0), 0.0, 1.0)
    count, _, stats, _ = cv2.connectedComponentsWithStats((darkness > 0.3).astype(np.uint8))
    ys, xs = np.mgrid[: gray.shape[0], : gray.shape[1]]
    centres = []
    for label in range(1, count):
        if not 15 <= stats[label, cv2.CC_STAT_AREA] <= 120:
            continue
        # Weight the dot's surroundings too, so the soft edge contributes its sub-pixel information.
        x, y, w, h = stats[label, :4]
        box = (slice(max(y - 2, 0), y + h + 2), slice(max(x - 2, 0), x + w + 2))
        weight = darkness[box]
        centres.append([np.sum(weight * xs[box]) / weight.sum(), np.sum(weight * ys[box]) / weight.sum()])
    return np.array(centres)


def _match(points: np.ndarray, to: np.ndarray, max_px: float) -> np.ndarray:
    """For each of `to`, the nearest of `points` (NaN where none is within `max_px`)."""
    distance = np.linalg.norm(to[:, None, :] - points[None, :, :], axis=-1)
    nearest = np.argmin(distance, axis=1)
    matched = points[nearest].astype(float)
    matched[distance[np.arange(len(to)), nearest] > max_px] = np.nan
    return matched


def test_frames_are_rgb_uint8_of_the_requested_size() -> None:
    rng = np.random.default_rng(0)
    for width, height in ((320, 240), (160, 120)):
        small = GelSightRenderer(width, height)
        for contact in (None, PRESS):
            frame = small.render(contact, rng)
            assert frame.shape == (height, width, 3)
            assert frame.dtype == np.uint8
        assert small.marker_positions(None).shape == (MARKER_ROWS * MARKER_COLS, 2)


def test_rest_frames_differ_only_by_noise(renderer: GelSightRenderer) -> None:
    rng = np.random.default_rng(1)
    first, second = (renderer.render(None, rng).astype(np.float32) for _ in range(2))
    difference = np.abs(first - second)
    assert 0.3 < difference.mean() < 3.0  # noise is there, and it is small
    # Noise has no structure: averaging frames converges to one image.
    mean_a = np.mean([renderer.render(None, rng) for _ in range(16)], axis=0)
    mean_b = np.mean([renderer.render(None, rng) for _ in range(16)], axis=0)
    assert np.abs(mean_a - mean_b).mean() < 0.8
    # Flicker stays below 1% of the brightness.
    brightness = np.array([renderer.render(None, rng).mean() for _ in range(40)])
    assert np.ptp(brightness) / brightness.mean() < 0.02
    assert brightness.std() > 0.0


def test_rest_markers_form_the_7x9_grid(renderer: GelSightRenderer) -> None:
    rest = renderer.marker_positions(None)
    np.testing.assert_array_equal(rest, renderer.rest_positions)
    grid = rest.reshape(MARKER_ROWS, MARKER_COLS, 2)
    xs, ys = grid[..., 0].mean(axis=0), grid[..., 1].mean(axis=1)
    assert np.all(np.diff(xs) > 25.0) and np.all(np.diff(ys) > 25.0)
    assert np.abs(grid[..., 0] - xs[None, :]).max() < 1.5  # columns are straight to within print jitter
    assert np.abs(grid[..., 1] - ys[:, None]).max() < 1.5
    assert rest[:, 0].min() > 16 and rest[:, 0].max() < 320 - 16  # a margin all round
    assert rest[:, 1].min() > 16 and rest[:, 1].max() < 240 - 16


def test_pressing_deeper_pushes_markers_further_out(renderer: GelSightRenderer) -> None:
    means = []
    for depth in (0.25, 0.5, 1.0, 1.5):
        contact = TactileContact(depth, (0.0, 0.0), (0.45, 0.55), 0.15)
        radial = _radial(renderer, contact, renderer.marker_positions(contact))
        assert np.all(radial > 0.0)
        means.append(radial.mean())
    assert np.all(np.diff(means) > 0.0)
    assert 1.0 < means[-1] < 8.0  # visible to a tracker, but not past the next marker


def test_press_displacement_has_positive_divergence_under_the_patch(renderer: GelSightRenderer) -> None:
    displacement = (renderer.marker_positions(PRESS) - renderer.rest_positions).reshape(
        MARKER_ROWS, MARKER_COLS, 2
    )
    grid = renderer.rest_positions.reshape(MARKER_ROWS, MARKER_COLS, 2)
    spacing_x = np.mean(np.diff(grid[..., 0], axis=1))
    spacing_y = np.mean(np.diff(grid[..., 1], axis=0))
    divergence = (
        np.gradient(displacement[..., 0], axis=1) / spacing_x
        + np.gradient(displacement[..., 1], axis=0) / spacing_y
    )
    centre = np.array([160.0, 120.0])
    under_patch = np.linalg.norm(grid - centre, axis=-1) < PRESS.radius * 320
    assert under_patch.sum() >= 4
    assert np.all(divergence[under_patch] > 0.02)


def test_shear_moves_markers_under_the_patch_along_it(renderer: GelSightRenderer) -> None:
    shear_mm = (0.2, -0.1)
    pressed = TactileContact(0.5, (0.0, 0.0), (0.5, 0.5), 0.15)
    sheared = TactileContact(0.5, shear_mm, (0.5, 0.5), 0.15)
    shift = renderer.marker_positions(sheared) - renderer.marker_positions(pressed)
    direction = np.array(shear_mm) / np.linalg.norm(shear_mm)
    under_patch = np.linalg.norm(renderer.rest_positions - [160.0, 120.0], axis=1) < 0.15 * 320
    cosine = shift[under_patch] @ direction / np.linalg.norm(shift[under_patch], axis=1)
    assert np.all(cosine > 0.999)
    full_shear_px = np.linalg.norm(shear_mm) / renderer.mm_per_px
    magnitude = np.linalg.norm(shift, axis=1)
    assert magnitude[under_patch].min() > 0.4 * full_shear_px
    assert magnitude[under_patch].max() <= full_shear_px + 1e-9
    assert magnitude[under_patch].mean() > magnitude[~under_patch].mean()  # it falls off away from the patch


def test_the_patch_changes_much_more_than_the_rest(renderer: GelSightRenderer) -> None:
    rng = np.random.default_rng(2)
    reference = renderer.render(None, rng).astype(np.float32)
    pressed = renderer.render(PRESS, rng).astype(np.float32)
    change = np.abs(pressed - reference).mean(axis=2)
    ys, xs = np.mgrid[:240, :320]
    distance = np.hypot(xs - 160.0, ys - 120.0) / (PRESS.radius * 320)
    inside, outside = change[distance < 0.8].mean(), change[distance > 2.0].mean()
    assert inside > 10.0
    assert inside > 5.0 * outside


def test_detected_blobs_move_outward_as_the_ground_truth_says(renderer: GelSightRenderer) -> None:
    rng = np.random.default_rng(4)
    contact = TactileContact(1.2, (0.0, 0.0), (0.5, 0.5), 0.15)
    reference = _match(_detect_markers(renderer.render(None, rng)), renderer.rest_positions, 3.0)
    pressed = _match(_detect_markers(renderer.render(contact, rng)), renderer.marker_positions(contact), 3.0)
    assert np.isfinite(reference).all(), "every rest marker is detected"
    found = np.isfinite(pressed).all(axis=1)
    assert found.sum() >= 55  # shading may hide a dot or two under the patch, not more
    np.testing.assert_allclose(reference, renderer.rest_positions, atol=0.3)

    centre = np.array([160.0, 120.0])
    outward = reference[found] - centre
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    measured = np.sum((pressed[found] - reference[found]) * outward, axis=1)
    near = np.linalg.norm(reference[found] - centre, axis=1) < 2.0 * contact.radius * 320
    assert measured[near].mean() > 1.0
    assert np.mean(measured[near] > 0.0) > 0.9
    truth = renderer.marker_positions(contact)[found] - renderer.rest_positions[found]
    assert np.median(np.linalg.norm(pressed[found] - reference[found] - truth, axis=1)) < 0.3


def test_fixed_seed_and_rng_reproduce_the_sequence() -> None:
    contacts = [None, PRESS, TactileContact(0.7, (0.1, 0.05), (0.3, 0.6), 0.1), None]

    def sequence(seed: int, rng_seed: int) -> list[np.ndarray]:
        gel = GelSightRenderer(seed=seed)
        rng = np.random.default_rng(rng_seed)
        return [gel.render(contact, rng) for contact in contacts]

    first, again = sequence(5, 9), sequence(5, 9)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], sequence(5, 10)[0])  # another rng: other noise
    assert not np.array_equal(first[0], sequence(6, 9)[0])  # another gel
