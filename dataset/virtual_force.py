"""Virtual force (VTAM paper eq. 3): a 3-D deformation proxy of each GelSight frame against a no-contact one.

The paper takes the flow u = (ux, uy) from a no-contact reference frame I0 to the current frame It and
defines fx = E[ux], fy = E[uy], fz = E[div u]. This module computes that proxy three ways:

- ``paper``: dense Farneback flow (OpenCV's usual parameters, as the reference code), fx, fy = mean flow and
  fz = mean divergence of the Gaussian-smoothed flow, both over the marker region;
- ``dis``: the same reduction on DIS optical flow, a much faster dense flow;
- ``markers``: the gel's marker dots, detected once on the reference and tracked with pyramidal
  Lucas-Kanade; an affine fit of the marker displacements gives fx, fy (the fit at the markers' centroid, the
  mean displacement when every marker is tracked) and fz (the trace of the fit's linear part).

Axes and units, the same for every method so they can be compared and swapped:

- x points right and y down in the image, as the sensor's pixels do;
- fx, fy are displacements in pixels at the resolution of the frames given (0.06 mm/px at 320x240, RIG.md);
- fz is a divergence, pixels per pixel (dimensionless, the same at any resolution); pressing pushes the
  markers outward, so fz > 0 when pressing and 0 without contact. It is a geometric proxy, not newtons.

Why the region matters (TRAINING.md): by Gauss's theorem the mean divergence over a region is the flux
through its border divided by its area. Over the whole frame fz would depend only on the outermost pixels,
where dense flow is least reliable, so the dense methods average over the rectangle spanned by the markers
detected on the reference (an interior rectangle when a gel has no markers). The least-squares slope of a
displacement component along its own axis is, by summation by parts, a mean of the derivative weighted by a
parabola that vanishes at the edge of the markers' span, so the ``markers`` fz weights the interior most and
needs no smoothing: it is the method least exposed to the border. (A toy check on a 7x9 grid: for a compact
Gaussian expansion, which integrates to ~0 over a large region, the uniform mean gives 0.0004 for a centred
press and 0.0027 off-centre, the affine trace 0.0031 and 0.0027. The simulator's press has a 1/r far field,
for which the two agree within ~25%.)

`DEFAULT_METHOD` is the one that won ``python -m bench.virtual_force``. `choose_reference` finds the
no-contact reference automatically when an episode stores no calibration frame, and says what it chose.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

METHODS = ("paper", "dis", "markers")
# `python -m bench.virtual_force` (320x240, one thread): markers wins. Centred contacts r = 1.000 for fz~depth,
# fx~shear x, fy~shear y and 100% signs in every variant (clean, JPEG q95, 4% drift, noise, drift+JPEG), like
# paper (1.000) and dis (>= 0.999); a contact-free fz floor of 0.04-0.23% of a 1 mm press (paper 0.08-0.21%,
# dis 0.19-1.14%); the best mean r including off-centre contacts (0.879; paper 0.876, dis 0.868); and the
# fastest, 1450-2200 frames/s/core against ~1000 (dis) and ~70 (paper). The bench prints the full table.
DEFAULT_METHOD = "markers"

MIN_TRACKED_MARKERS = 6  # an affine fit has 3 unknowns per axis; twice that keeps one bad track from ruling
_MIN_SIDE_PX = 32
_REFERENCE_WIDTH = 320.0  # the marker size and window constants below are for 320-px-wide frames
_MARKER_RADIUS_PX = 4.0  # GelSight Mini dot radius at 320x240

# Farneback's parameters from the reference code (OpenCV's documented example values).
_FARNEBACK_PYR_SCALE, _FARNEBACK_LEVELS, _FARNEBACK_WINSIZE = 0.5, 3, 15
_FARNEBACK_ITERATIONS, _FARNEBACK_POLY_N, _FARNEBACK_POLY_SIGMA = 3, 5, 1.2
_DIVERGENCE_SIGMA = 2.0  # px: smoothing of the dense flow before its divergence, as the reference code
# As the preset is: its finest scale (1/4 resolution) measured better than 1/2 on the bench (fz r 0.9994 vs
# 0.998, a contact-free floor of 0.002 px vs 0.12 px) and 3x faster; variational refinement made it worse.
_DIS_PRESET = cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST

_LK_WINDOW_PX = 15  # at 320 px wide: a dot (8 px) and its ring of gel
_LK_LEVELS = 2  # pyramid levels: covers displacements up to ~4x the half window, beyond any press
_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01)
_INTERIOR_MARGIN = 0.1  # fraction of each side left out when a gel shows too few markers for a region


def _odd(value: float, minimum: int = 3) -> int:
    size = max(round(value), minimum)
    return size if size % 2 else size + 1


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown virtual-force method {method!r}; choose one of {', '.join(METHODS)}")


def _check_image(image: object, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """`image` as an (H, W, 3) uint8 array, or a ValueError saying what is wrong with it."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array (H, W, 3) uint8 RGB, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3) RGB, got {image.shape}")
    if min(image.shape[:2]) < _MIN_SIDE_PX:
        raise ValueError(f"{name} is {image.shape[1]}x{image.shape[0]}; at least {_MIN_SIDE_PX} px a side")
    if shape is not None and image.shape != shape:
        raise ValueError(f"{name} has shape {image.shape} but the reference has {shape}")
    return image


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def detect_markers(image: np.ndarray) -> np.ndarray:
    """Centres (M, 2) float32, pixels (x, y), of the dark marker dots in a no-contact uint8 RGB or grey frame.

    Dots are found as regions clearly darker than the local gel brightness (a morphological closing wider
    than a dot removes them and keeps the LED gradients), so uneven lighting does not matter; faint dust and
    scratches are too light, and blobs touching the image border are dropped as partial.
    """
    gray = _gray(image) if image.ndim == 3 else image
    scale = gray.shape[1] / _REFERENCE_WIDTH
    kernel = np.ones((_odd(4 * _MARKER_RADIUS_PX * scale),) * 2, np.uint8)
    background = cv2.morphologyEx(gray, cv2.MORPH_CLOSE, kernel).astype(np.float32)
    darkness = 1.0 - gray.astype(np.float32) / np.maximum(background, 1.0)
    _, _, stats, centroids = cv2.connectedComponentsWithStats((darkness > 0.3).astype(np.uint8))
    x, y, w, h, area = (stats[1:, i] for i in range(5))
    dot_area = math.pi * (_MARKER_RADIUS_PX * scale) ** 2
    keep = (
        (area >= 0.2 * dot_area)
        & (area <= 4.0 * dot_area)
        & (x > 0)
        & (y > 0)
        & (x + w < gray.shape[1])
        & (y + h < gray.shape[0])
    )
    return centroids[1:][keep].astype(np.float32).reshape(-1, 2)


def _marker_region(markers: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, x1, y0, y1), half-open: the rectangle spanned by the markers, or an interior one without them.

    It stays one pixel inside the frame so that every central difference of the divergence is interior.
    """
    if len(markers) >= 4:
        x0, y0 = np.floor(markers.min(axis=0)).astype(int)
        x1, y1 = np.ceil(markers.max(axis=0)).astype(int) + 1
    else:
        x0, x1 = int(_INTERIOR_MARGIN * width), round((1 - _INTERIOR_MARGIN) * width)
        y0, y1 = int(_INTERIOR_MARGIN * height), round((1 - _INTERIOR_MARGIN) * height)
    x0, y0 = max(int(x0), 1), max(int(y0), 1)
    x1, y1 = min(int(x1), width - 1), min(int(y1), height - 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError(f"the marker region x {x0}..{x1}, y {y0}..{y1} is too small for a divergence")
    return x0, x1, y0, y1


def _blur_radius(sigma: float) -> int:
    return math.ceil(4.0 * sigma)


def smoothed_divergence(flow: np.ndarray, sigma: float = _DIVERGENCE_SIGMA) -> np.ndarray:
    """div u (H, W) of the Gaussian-smoothed flow (H, W, 2), central differences (`np.gradient`).

    The reference computation that `mean_divergence` reproduces from the region's border alone.
    """
    size = 2 * _blur_radius(sigma) + 1
    smooth = cv2.GaussianBlur(flow, (size, size), sigma)
    return np.gradient(smooth[..., 0], axis=1) + np.gradient(smooth[..., 1], axis=0)


def mean_divergence(
    flow: np.ndarray, region: tuple[int, int, int, int], sigma: float = _DIVERGENCE_SIGMA
) -> float:
    """Mean over `region` (x0, x1, y0, y1) of `smoothed_divergence(flow, sigma)`, from four thin strips.

    The central differences telescope: summed along a row of the region, d(ux)/dx leaves only the two
    columns at each end. So only the smoothed flow on the region's border is needed, which is the flux form
    of Gauss's theorem and ~20x cheaper than smoothing the whole field. The strips are blurred with
    `sigma`'s full kernel radius of context, so the values equal those of the whole-image blur.
    """
    x0, x1, y0, y1 = region
    height, width = flow.shape[:2]
    radius = _blur_radius(sigma)
    size = 2 * radius + 1

    def smoothed(component: int, rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
        """The smoothed component on rows x cols, blurred from a crop with the kernel's context."""
        r0, r1 = max(rows[0] - radius, 0), min(rows[1] + radius, height)
        c0, c1 = max(cols[0] - radius, 0), min(cols[1] + radius, width)
        crop = np.ascontiguousarray(flow[r0:r1, c0:c1, component])
        blurred = cv2.GaussianBlur(crop, (size, size), sigma)
        return blurred[rows[0] - r0 : rows[1] - r0, cols[0] - c0 : cols[1] - c0]

    # Columns x0-1, x0 and x1-1, x1 of the smoothed ux over the region's rows; rows likewise for uy.
    left, right = smoothed(0, (y0, y1), (x0 - 1, x0 + 1)), smoothed(0, (y0, y1), (x1 - 1, x1 + 1))
    top, bottom = smoothed(1, (y0 - 1, y0 + 1), (x0, x1)), smoothed(1, (y1 - 1, y1 + 1), (x0, x1))
    d_ux_dx = float(np.sum(right) - np.sum(left)) / (2.0 * (x1 - x0) * (y1 - y0))
    d_uy_dy = float(np.sum(bottom) - np.sum(top)) / (2.0 * (x1 - x0) * (y1 - y0))
    return d_ux_dx + d_uy_dy


class _Backend(Protocol):
    def __call__(self, gray: np.ndarray) -> tuple[float, float, float]: ...


class _DenseBackend:
    """fx, fy = mean flow and fz = mean divergence of the smoothed flow, over the marker region."""

    def __init__(self, region: tuple[int, int, int, int], flow: Callable[[np.ndarray], np.ndarray]) -> None:
        self._region = region
        self._flow = flow

    def __call__(self, gray: np.ndarray) -> tuple[float, float, float]:
        flow = self._flow(gray)
        x0, x1, y0, y1 = self._region
        fx, fy = cv2.mean(flow[y0:y1, x0:x1])[:2]
        return fx, fy, mean_divergence(flow, self._region)


def _farneback(reference: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    def flow(gray: np.ndarray) -> np.ndarray:
        return np.asarray(
            cv2.calcOpticalFlowFarneback(  # type: ignore[call-overload]  # flow=None: OpenCV allocates it
                reference,
                gray,
                None,
                _FARNEBACK_PYR_SCALE,
                _FARNEBACK_LEVELS,
                _FARNEBACK_WINSIZE,
                _FARNEBACK_ITERATIONS,
                _FARNEBACK_POLY_N,
                _FARNEBACK_POLY_SIGMA,
                0,
            )
        )

    return flow


def _dis(reference: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    dis = cv2.DISOpticalFlow.create(_DIS_PRESET)

    def flow(gray: np.ndarray) -> np.ndarray:
        # flow=None, never a reused buffer: DIS would start from it and make frames depend on each other.
        return np.asarray(dis.calc(reference, gray, None))  # type: ignore[call-overload]

    return flow


class _MarkerBackend:
    """Lucas-Kanade tracks of the reference's markers, reduced by one least-squares affine fit.

    The fit u(p) = A (p - c) + b, with c the centroid of all reference markers, gives fx, fy = b and
    fz = trace A. With every marker tracked b is exactly their mean displacement; when some are lost (status
    flag, or a jump past half the marker spacing), the fit over the rest still estimates the field at c, so
    a marker hidden by contact shading does not bias the mean towards the others.
    """

    def __init__(self, reference: np.ndarray, markers: np.ndarray) -> None:
        if len(markers) < MIN_TRACKED_MARKERS:
            raise ValueError(
                f"found {len(markers)} markers on the reference, the markers method needs at least"
                f" {MIN_TRACKED_MARKERS}: is it a no-contact frame of a gel with markers? Use 'dis' otherwise"
            )
        scale = reference.shape[1] / _REFERENCE_WIDTH
        window = _odd(_LK_WINDOW_PX * scale)
        self._window = (window, window)
        self._points = markers.reshape(-1, 1, 2).astype(np.float32)
        # OpenCV's Python binding takes no prebuilt pyramid (C++ does), so LK rebuilds the reference's; it
        # costs ~0.1 ms.
        self._reference = reference
        offsets = markers.astype(np.float64) - markers.mean(axis=0)
        self._design = np.column_stack([offsets, np.ones(len(markers))])  # (M, 3): x - cx, y - cy, 1
        self._solve_all = np.linalg.pinv(self._design)  # (3, M): the fit when every marker is tracked
        spacing = np.linalg.norm(markers[:, None, :] - markers[None, :, :], axis=-1)
        np.fill_diagonal(spacing, np.inf)
        self._max_jump_sq = (0.5 * float(np.median(spacing.min(axis=1)))) ** 2

    def __call__(self, gray: np.ndarray) -> tuple[float, float, float]:
        moved, status, _ = cv2.calcOpticalFlowPyrLK(  # type: ignore[call-overload]  # nextPts=None
            self._reference,
            gray,
            self._points,
            None,
            winSize=self._window,
            maxLevel=_LK_LEVELS,
            criteria=_LK_CRITERIA,
        )
        displacement = (moved - self._points).reshape(-1, 2).astype(np.float64)
        tracked = (status.ravel() == 1) & (np.sum(displacement**2, axis=1) < self._max_jump_sq)
        if tracked.all():
            coefficients = self._solve_all @ displacement
        elif tracked.sum() >= MIN_TRACKED_MARKERS:
            coefficients = np.linalg.lstsq(self._design[tracked], displacement[tracked], rcond=None)[0]
        else:
            return math.nan, math.nan, math.nan
        # Rows: d/dx, d/dy, value at the centroid; columns: ux, uy.
        return (
            float(coefficients[2, 0]),
            float(coefficients[2, 1]),
            float(coefficients[0, 0] + coefficients[1, 1]),
        )


class Estimator:
    """The virtual force of frames against one no-contact reference, one frame at a time.

    Everything that depends only on the reference (its grey image, marker detection, the region, the
    Lucas-Kanade pyramid) is computed once here, so a converter can stream an episode without holding it.
    Each call is independent of the previous ones: streaming gives exactly what `estimate` gives.
    """

    def __init__(self, reference: np.ndarray, *, method: str = DEFAULT_METHOD) -> None:
        """`reference`: (H, W, 3) uint8 RGB no-contact frame; `method`: one of `METHODS`."""
        _check_method(method)
        self.shape: tuple[int, ...] = _check_image(reference, "reference").shape
        self.method = method
        gray = _gray(reference)
        self.markers: np.ndarray = detect_markers(gray)  # (M, 2) px on the reference
        height, width = gray.shape
        self.region: tuple[int, int, int, int] = _marker_region(self.markers, width, height)
        backend: _Backend
        if method == "markers":
            backend = _MarkerBackend(gray, self.markers)
        else:
            backend = _DenseBackend(self.region, (_farneback if method == "paper" else _dis)(gray))
        self._backend = backend

    def __call__(self, frame: np.ndarray, *, name: str = "frame") -> np.ndarray:
        """(3,) float32 fx, fy (px), fz (px/px) of `frame`, (H, W, 3) uint8 RGB like the reference.

        NaN only for the markers method when fewer than `MIN_TRACKED_MARKERS` markers could be tracked.
        `name` labels the frame in error messages.
        """
        gray = _gray(_check_image(frame, name, self.shape))
        return np.array(self._backend(gray), dtype=np.float32)


def estimate(
    reference: np.ndarray, frames: np.ndarray | Iterable[np.ndarray], *, method: str = DEFAULT_METHOD
) -> np.ndarray:
    """Virtual force (N, 3) float32 [fx, fy, fz] of each frame against the no-contact `reference`.

    `reference` is an (H, W, 3) uint8 RGB frame; `frames` an (N, H, W, 3) uint8 array or any iterable of
    (H, W, 3) frames of the same shape. fx, fy: mean displacement in px (x right, y down); fz: mean divergence
    in px/px, > 0 when pressing (see the module docstring). Raises ValueError on a bad shape, dtype or method.
    """
    estimator = Estimator(reference, method=method)
    if isinstance(frames, np.ndarray) and frames.ndim != 4:
        raise ValueError(
            f"frames must be an (N, H, W, 3) uint8 array or a sequence of frames, got {frames.shape}"
        )
    forces = [estimator(frame, name=f"frame {index}") for index, frame in enumerate(frames)]
    return np.array(forces, dtype=np.float32).reshape(len(forces), 3)


@dataclass(frozen=True)
class ReferenceChoice:
    """The no-contact reference of an episode and why it was chosen (record `metadata()` with the data)."""

    frame: np.ndarray  # (H, W, 3) uint8 RGB
    indices: tuple[int, ...]  # episode frames averaged into `frame`; empty for a stored calibration frame
    source: str  # "calibration" or "auto"
    reason: str  # one sentence for the dataset's metadata

    def metadata(self) -> dict[str, object]:
        """JSON-friendly record of the choice (without the image)."""
        return {"source": self.source, "indices": list(self.indices), "reason": self.reason}


def _evenly_spaced(count: int, at_most: int) -> np.ndarray:
    return np.unique(np.linspace(0, count - 1, min(count, at_most)).round().astype(int))


def _mean_frame(frames: Sequence[np.ndarray] | np.ndarray, indices: Sequence[int]) -> np.ndarray:
    total = np.zeros(frames[indices[0]].shape, np.float32)
    for index in indices:
        total += frames[index]
    return np.rint(total / len(indices)).astype(np.uint8)


def choose_reference(
    frames: Sequence[np.ndarray] | np.ndarray,
    *,
    calibration: np.ndarray | None = None,
    window: int = 10,
    max_candidates: int = 256,
) -> ReferenceChoice:
    """The episode's no-contact reference: `calibration` when the episode stores one, else found in `frames`.

    Pressing only ever adds divergence, so against any provisional reference the contact-free frames are
    those of least fz. Starting from the median of a few frames spread over the episode (contact-free when
    most of it is), it re-references twice on the least-compressed frame, which also handles an episode that
    is mostly in contact, then averages up to `window` frames of the longest run whose fz is within the noise
    (or 5% of the episode's range) of the minimum: the fork's mean-of-10, taken from frames shown to be free.
    Frames are only indexed, never copied as a whole; at most `max_candidates` evenly spaced ones are read.
    """
    if calibration is not None:
        shape = _check_image(calibration, "calibration frame").shape
        if len(frames) and _check_image(frames[0], "frame 0").shape != shape:
            raise ValueError(
                f"calibration frame has shape {shape} but the episode's frames have {frames[0].shape}"
            )
        return ReferenceChoice(calibration, (), "calibration", "the calibration frame stored in the episode")
    if window < 1 or max_candidates < 2:
        raise ValueError(f"window ({window}) must be >= 1 and max_candidates ({max_candidates}) >= 2")
    if len(frames) == 0:
        raise ValueError("no frames to choose a reference from, and no calibration frame")
    shape = _check_image(frames[0], "frame 0").shape
    sample = _evenly_spaced(len(frames), max_candidates)
    for index in sample:
        _check_image(frames[index], f"frame {index}", shape)
    if len(sample) == 1:
        return ReferenceChoice(frames[0].copy(), (0,), "auto", "the episode's only frame")

    provisional = np.median(np.stack([frames[i] for i in _evenly_spaced(len(frames), 15)]), axis=0)
    candidate = provisional.astype(np.uint8)
    method = "markers"
    fz: np.ndarray = np.zeros(len(sample))
    for _ in range(3):  # provisional, then twice the least-compressed frame
        try:
            estimator = Estimator(candidate, method=method)
        except ValueError:  # a gel without markers: dense flow still sees the expansion
            method = "dis"
            estimator = Estimator(candidate, method=method)
        fz = np.array([estimator(frames[i])[2] for i in sample], dtype=np.float64)
        fz = np.where(np.isfinite(fz), fz, np.inf)
        candidate = np.asarray(frames[sample[int(np.argmin(fz))]])

    # fz's noise from the robust spread of second differences of consecutive samples: a steady press ramp
    # has none, and the few jumps where contact starts or ends do not move the median.
    finite = fz[np.isfinite(fz)]
    second = np.diff(finite, 2)
    noise = 1.4826 * float(np.median(np.abs(second))) / math.sqrt(6.0) if len(second) else 0.0
    tolerance = max(3.0 * noise, 0.05 * float(np.ptp(finite)), 1e-6)
    free = fz <= finite.min() + tolerance
    # The longest run of consecutive free samples: a stable stretch, not a frame passing through zero.
    best_start, best_length, start = 0, 0, None
    for position, is_free in enumerate([*free, False]):
        if is_free and start is None:
            start = position
        elif not is_free and start is not None:
            if position - start > best_length:
                best_start, best_length = start, position - start
            start = None
    run = sample[best_start : best_start + best_length]
    chosen = run[_evenly_spaced(len(run), window)]
    reference = _mean_frame(frames, chosen.tolist())
    reason = (
        f"mean of {len(chosen)} frames from {chosen[0]}..{chosen[-1]}: the longest run of least-compressed"
        f" frames ({method} fz within {tolerance:.2g} of the minimum over {len(sample)} sampled frames;"
        f" the most pressed sampled frame is {float(np.max(finite) - np.min(finite)):.2g} above it)"
    )
    return ReferenceChoice(reference, tuple(int(i) for i in chosen), "auto", reason)
