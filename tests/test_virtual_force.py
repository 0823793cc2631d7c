"""Virtual force (paper eq. 3) on simulated GelSight frames: signs, monotonicity, streaming, bad input, reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from collect.sim.state import TactileContact
from collect.sim.tactile import GelSightRenderer
from dataset.virtual_force import (
    DEFAULT_METHOD,
    METHODS,
    Estimator,
    choose_reference,
    detect_markers,
    estimate,
    mean_divergence,
    smoothed_divergence,
)

CENTRE = (0.5, 0.5)


def _press(depth: float, shear: tuple[float, float] = (0.0, 0.0)) -> TactileContact:
    return TactileContact(depth, shear, CENTRE, 0.15)


@pytest.fixture(scope="module")
def renderer() -> GelSightRenderer:
    return GelSightRenderer(seed=1)


@pytest.fixture(scope="module")
def reference(renderer: GelSightRenderer) -> np.ndarray:
    rng = np.random.default_rng(10)
    return np.mean([renderer.render(None, rng) for _ in range(5)], axis=0).round().astype(np.uint8)


def _frames(renderer: GelSightRenderer, contacts: list[TactileContact | None], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([renderer.render(contact, rng) for contact in contacts])


def test_default_is_one_of_the_methods() -> None:
    assert DEFAULT_METHOD in METHODS


@pytest.mark.parametrize("method", METHODS)
def test_shapes_and_dtype(renderer: GelSightRenderer, reference: np.ndarray, method: str) -> None:
    frames = _frames(renderer, [None, _press(0.5)], seed=1)
    forces = estimate(reference, frames, method=method)
    assert forces.shape == (2, 3) and forces.dtype == np.float32
    assert estimate(reference, list(frames), method=method).shape == (2, 3)
    assert estimate(reference, [], method=method).shape == (0, 3)
    single = Estimator(reference, method=method)(frames[0])
    assert single.shape == (3,) and single.dtype == np.float32


@pytest.mark.parametrize("method", METHODS)
def test_no_contact_is_near_zero_and_pressing_deeper_raises_fz(
    renderer: GelSightRenderer, reference: np.ndarray, method: str
) -> None:
    depths = [0.25, 0.5, 1.0, 1.5]
    frames = _frames(renderer, [None, None, *(_press(d) for d in depths)], seed=2)
    forces = estimate(reference, frames, method=method)
    free, pressed = forces[:2], forces[2:]
    assert np.all(pressed[:, 2] > 0.0)
    assert np.all(np.diff(pressed[:, 2]) > 0.0), pressed[:, 2]
    assert np.abs(free[:, :2]).max() < 0.02  # px
    assert np.abs(free[:, 2]).max() < 0.02 * pressed[2, 2]  # under 2% of a 1 mm press
    # A centred press spreads symmetrically: it barely moves the mean.
    assert np.abs(pressed[:, :2]).max() < 0.1


@pytest.mark.parametrize("method", METHODS)
def test_fx_fy_follow_the_shear(renderer: GelSightRenderer, reference: np.ndarray, method: str) -> None:
    shears = [(0.2, 0.0), (-0.2, 0.0), (0.0, 0.2), (0.0, -0.2)]
    forces = estimate(reference, _frames(renderer, [_press(0.8, s) for s in shears], seed=3), method=method)
    expected = np.sign(np.array(shears))
    along = np.abs(expected) > 0
    np.testing.assert_array_equal(np.sign(forces[:, :2][along]), expected[along])
    assert np.all(np.abs(forces[:, :2][along]) > 0.3)  # 0.2 mm = 3.3 px at the patch, less on average
    assert np.all(np.abs(forces[:, :2][~along]) < 0.1 * np.abs(forces[:, :2][along]))


def test_methods_share_units(renderer: GelSightRenderer, reference: np.ndarray) -> None:
    frames = _frames(renderer, [_press(1.0, (0.25, -0.15))], seed=4)
    forces = np.stack([estimate(reference, frames, method=method)[0] for method in METHODS])
    # Mean displacement in px and mean divergence agree to within the methods' different weighting.
    assert np.ptp(forces[:, 0]) < 0.3 * np.abs(forces[:, 0]).mean()
    assert np.ptp(forces[:, 1]) < 0.3 * np.abs(forces[:, 1]).mean()
    assert forces[:, 2].max() < 2.0 * forces[:, 2].min()


@pytest.mark.parametrize("method", METHODS)
def test_streaming_equals_estimate(renderer: GelSightRenderer, reference: np.ndarray, method: str) -> None:
    frames = _frames(renderer, [_press(0.7, (0.1, 0.0)), None, _press(1.2)], seed=5)
    batch = estimate(reference, frames, method=method)
    estimator = Estimator(reference, method=method)
    streamed = np.stack([estimator(frame) for frame in reversed(frames)])[::-1]  # order does not matter
    np.testing.assert_array_equal(streamed, batch)


def test_a_hidden_marker_does_not_bias_the_marker_method(
    renderer: GelSightRenderer, reference: np.ndarray
) -> None:
    contact = _press(1.0, (0.15, 0.1))
    frame = _frames(renderer, [contact], seed=6)[0]
    hidden = frame.copy()
    # Paint the marker nearest the patch over with the gel around it, as strong shading can.
    x, y = np.rint(renderer.marker_positions(contact)[31]).astype(int)
    gel = np.median(frame[y - 12 : y + 13, x + 9 : x + 13].reshape(-1, 3), axis=0)
    cv2.circle(hidden, (int(x), int(y)), 7, gel.tolist(), -1)
    estimator = Estimator(reference, method="markers")
    np.testing.assert_allclose(estimator(hidden), estimator(frame), rtol=0.05, atol=0.01)


def test_the_flux_form_equals_the_mean_of_the_smoothed_divergence() -> None:
    rng = np.random.default_rng(0)
    flow = cv2.GaussianBlur(rng.normal(0.0, 1.0, (60, 80, 2)).astype(np.float32), (0, 0), 3.0)
    for region in ((10, 70, 8, 50), (1, 79, 1, 59), (3, 20, 40, 58)):
        x0, x1, y0, y1 = region
        direct = smoothed_divergence(flow)[y0:y1, x0:x1].mean()
        assert mean_divergence(flow, region) == pytest.approx(float(direct), abs=1e-6)


def test_markers_are_found_on_the_reference(renderer: GelSightRenderer, reference: np.ndarray) -> None:
    found = detect_markers(reference)
    assert len(found) == 63
    distance = np.linalg.norm(renderer.rest_positions[:, None] - found[None], axis=-1).min(axis=1)
    assert distance.max() < 0.5


def test_bad_input_says_what_is_wrong(reference: np.ndarray) -> None:
    frame = reference.copy()
    with pytest.raises(ValueError, match="unknown virtual-force method 'flow'"):
        estimate(reference, [frame], method="flow")
    with pytest.raises(ValueError, match="reference must be uint8"):
        estimate(reference.astype(np.float32), [frame])
    with pytest.raises(ValueError, match=r"reference must have shape \(H, W, 3\)"):
        estimate(reference[..., 0], [frame])
    with pytest.raises(ValueError, match=r"frame 1 has shape \(120, 160, 3\) but the reference has"):
        estimate(reference, [frame, frame[::2, ::2]])
    with pytest.raises(ValueError, match=r"frames must be an \(N, H, W, 3\)"):
        estimate(reference, frame)
    with pytest.raises(ValueError, match="frame 0 must be a numpy array"):
        estimate(reference, [frame.tolist()])
    with pytest.raises(ValueError, match="at least 32 px"):
        estimate(reference[:20], [frame[:20]])


def test_a_gel_without_markers_works_with_dense_flow_only() -> None:
    plain = np.full((240, 320, 3), 150, np.uint8)
    with pytest.raises(ValueError, match="markers method needs at least"):
        Estimator(plain, method="markers")
    assert np.all(estimate(plain, [plain], method="dis") == 0.0)


def test_choose_reference_after_a_pressed_start(renderer: GelSightRenderer) -> None:
    contacts: list[TactileContact | None] = [_press(0.9, (0.05, 0.0))] * 12
    contacts += [_press(d) for d in (0.6, 0.3, 0.1)]
    contacts += [None] * 8
    contacts += [_press(d) for d in (0.4, 0.8, 1.2)] * 3
    frames = _frames(renderer, contacts, seed=7)
    choice = choose_reference(frames, window=5)
    assert choice.source == "auto" and 1 <= len(choice.indices) <= 5
    assert all(contacts[i] is None for i in choice.indices), choice.reason
    assert choice.frame.shape == frames[0].shape and choice.frame.dtype == np.uint8
    assert "mean of" in choice.reason
    assert choice.metadata()["indices"] == list(choice.indices)
    # The chosen reference sees the pressed frames as pressed.
    assert estimate(choice.frame, frames[:1])[0, 2] > 0.01


def test_choose_reference_in_a_free_start_and_from_calibration(renderer: GelSightRenderer) -> None:
    contacts: list[TactileContact | None] = [None] * 10 + [_press(d) for d in np.linspace(0.1, 1.0, 20)]
    frames = list(_frames(renderer, contacts, seed=8))
    choice = choose_reference(frames)
    assert all(contacts[i] is None for i in choice.indices), choice.reason
    assert len(choice.indices) == 10
    stored = choose_reference(frames, calibration=frames[0])
    assert stored.source == "calibration" and stored.indices == () and stored.frame is frames[0]
    with pytest.raises(ValueError, match="calibration frame has shape"):
        choose_reference(frames, calibration=frames[0][:100])
    with pytest.raises(ValueError, match="no frames"):
        choose_reference([])


def test_lighting_scales_the_sim_frame_and_defaults_to_none(renderer: GelSightRenderer) -> None:
    plain = renderer.render(_press(0.5), np.random.default_rng(9))
    same = renderer.render(_press(0.5), np.random.default_rng(9), lighting=1.0)
    np.testing.assert_array_equal(plain, same)
    brighter = renderer.render(_press(0.5), np.random.default_rng(9), lighting=(1.05, 1.0, 1.0))
    ratio = brighter.astype(np.float32).mean(axis=(0, 1)) / plain.astype(np.float32).mean(axis=(0, 1))
    assert ratio[0] == pytest.approx(1.05, abs=0.01) and ratio[1:] == pytest.approx(1.0, abs=0.005)
    with pytest.raises(ValueError, match="lighting takes one gain or three"):
        renderer.render(None, np.random.default_rng(0), lighting=(1.0, 1.0))  # type: ignore[arg-type]
