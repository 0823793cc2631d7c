"""How should the recorder store GelSight frames? Measures what each encoding does to optical flow.

Renders a sequence with known contacts (a press ramp, a shear ramp, an off-centre press), round-trips it
through each encoding, and compares, against the same computation on the raw frames:

- Farneback dense flow from the no-contact reference (mean of the first frames, as the dataset does) to each
  frame: end-point error over the marker region;
- the virtual force of TRAINING.md (mean flow x / y and mean divergence of the smoothed flow over the marker
  region): RMS error relative to the RMS of the raw signal, per component;
- sparse marker tracking (blob detection on the reference + pyramidal Lucas-Kanade): marker displacement
  error.

Then recommends the smallest encoding that stays under the thresholds.

Run: .venv/bin/python -m bench.tactile_quality
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import tyro

from collect.sim.state import TactileContact
from collect.sim.tactile import GelSightRenderer


@dataclass(frozen=True)
class BenchConfig:
    """What to render and what counts as preserving the flow."""

    seed: int = 0  # gel and noise seed
    reference_frames: int = 10  # no-contact frames averaged into the flow reference (the fork uses 10)
    max_epe_p95_px: float = (
        0.05  # an encoding passes when the p95 flow end-point error vs raw is below this ...
    )
    max_force_error: float = 0.01  # ... and every virtual-force component's relative RMS error is below this
    max_encode_ms: float = 10.0  # the recorder must keep up with 25 fps on one core with room to spare
    timing_repeats: int = 3  # encodes per frame when timing; the median is reported

    def __post_init__(self) -> None:
        if self.reference_frames < 1:
            raise ValueError("reference_frames must be at least 1: the flow needs a no-contact reference")


PRESS_RAMP_FRAMES = 12


@dataclass(frozen=True)
class Encoding:
    name: str
    extension: str  # cv2.imencode's format
    params: tuple[int, ...]  # cv2.imencode's parameters


ENCODINGS: tuple[Encoding, ...] = (
    *(Encoding(f"jpeg q{q}", ".jpg", (cv2.IMWRITE_JPEG_QUALITY, q)) for q in (75, 85, 90, 95, 100)),
    *(Encoding(f"png level {level}", ".png", (cv2.IMWRITE_PNG_COMPRESSION, level)) for level in (1, 3)),
)


@dataclass(frozen=True)
class Analysis:
    """Everything measured on one version (raw or decoded) of the sequence."""

    flows: np.ndarray  # (F, H, W, 2) Farneback flow from the reference to each contact frame
    forces: np.ndarray  # (F, 3) fx, fy, fz
    tracks: np.ndarray  # (F, 63, 2) Lucas-Kanade marker displacement from the reference, NaN where lost


@dataclass(frozen=True)
class Row:
    name: str
    bytes_per_frame: float
    encode_ms: float
    decode_ms: float
    epe_median: float
    epe_p95: float
    force_error: tuple[float, float, float]  # relative RMS error of fx, fy, fz
    track_median: float
    track_p95: float


def contact_sequence(reference_frames: int) -> list[TactileContact | None]:
    """No contact, then a centred press ramp, a shear ramp at full depth, and a smaller off-centre press."""
    contacts: list[TactileContact | None] = [None] * reference_frames
    contacts += [
        TactileContact(d, (0.0, 0.0), (0.5, 0.5), 0.15) for d in np.linspace(0.1, 1.2, PRESS_RAMP_FRAMES)
    ]
    contacts += [
        TactileContact(1.2, (0.25 * t, -0.12 * t), (0.5, 0.5), 0.15) for t in np.linspace(0.1, 1.0, 12)
    ]
    contacts += [TactileContact(0.8 * t, (0.0, 0.1 * t), (0.3, 0.65), 0.1) for t in np.linspace(0.15, 1.0, 8)]
    return contacts


def marker_region(renderer: GelSightRenderer) -> tuple[slice, slice]:
    """The rectangle spanned by the rest markers: the flow outside it is border-dominated (TRAINING.md)."""
    low = np.floor(renderer.rest_positions.min(axis=0)).astype(int)
    high = np.ceil(renderer.rest_positions.max(axis=0)).astype(int)
    return slice(int(low[1]), int(high[1]) + 1), slice(int(low[0]), int(high[0]) + 1)


def farneback(reference: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Dense flow (H, W, 2) from `reference` to `frame` (uint8 grey), with OpenCV's usual parameters."""
    flow = np.empty((*reference.shape, 2), np.float32)  # output only: no OPTFLOW_USE_INITIAL_FLOW
    return np.asarray(cv2.calcOpticalFlowFarneback(reference, frame, flow, 0.5, 3, 15, 3, 5, 1.2, 0))


def virtual_force(flow: np.ndarray, region: tuple[slice, slice]) -> np.ndarray:
    """(fx, fy, fz): mean flow and mean divergence of the Gaussian-smoothed flow over `region`."""
    smooth = cv2.GaussianBlur(flow, (0, 0), 2.0)
    divergence = np.gradient(smooth[..., 0], axis=1) + np.gradient(smooth[..., 1], axis=0)
    inside = flow[region]
    return np.array([inside[..., 0].mean(), inside[..., 1].mean(), divergence[region].mean()])


def detect_markers(gray: np.ndarray) -> np.ndarray:
    """Dark marker blobs (N, 2) px, (x, y), with OpenCV's blob detector."""
    params = cv2.SimpleBlobDetector.Params()
    params.blobColor = 0
    params.minArea, params.maxArea = 15.0, 200.0
    params.minThreshold, params.maxThreshold, params.thresholdStep = 20.0, 120.0, 10.0
    keypoints = cv2.SimpleBlobDetector.create(params).detect(gray)
    return np.array([kp.pt for kp in keypoints], dtype=np.float32).reshape(-1, 2)


def track_markers(reference: np.ndarray, frames: list[np.ndarray], rest_positions: np.ndarray) -> np.ndarray:
    """Displacement (F, 63, 2) of each rest marker from `reference` to each frame, by pyramidal Lucas-Kanade.

    Blobs are detected on the reference and assigned to the nearest ground-truth rest marker, so encodings are
    compared marker by marker; a marker with no blob within 3 px, or that LK loses, is NaN.
    """
    blobs = detect_markers(reference)
    distance = np.linalg.norm(rest_positions[:, None, :] - blobs[None, :, :], axis=-1)
    nearest = np.argmin(distance, axis=1)
    found = distance[np.arange(len(rest_positions)), nearest] < 3.0
    start = blobs[nearest].reshape(-1, 1, 2)
    tracks = np.full((len(frames), len(rest_positions), 2), np.nan)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.003)
    for index, frame in enumerate(frames):
        moved, status, _ = cv2.calcOpticalFlowPyrLK(
            reference, frame, start, np.empty_like(start), winSize=(21, 21), maxLevel=2, criteria=criteria
        )
        ok = found & (status.ravel() == 1)
        tracks[index, ok] = (moved - start).reshape(-1, 2)[ok]
    return tracks


def analyse(
    grays: list[np.ndarray], reference_frames: int, region: tuple[slice, slice], rest_positions: np.ndarray
) -> Analysis:
    """Flow, virtual force and marker tracks of one version of the sequence."""
    reference = np.mean(grays[:reference_frames], axis=0).round().astype(np.uint8)
    pressed = grays[reference_frames:]
    flows = np.stack([farneback(reference, gray) for gray in pressed])
    forces = np.stack([virtual_force(flow, region) for flow in flows])
    return Analysis(flows, forces, track_markers(reference, pressed, rest_positions))


def compare(
    name: str,
    sizes: list[int],
    encode_ms: float,
    decode_ms: float,
    got: Analysis,
    raw: Analysis,
    region: tuple[slice, slice],
) -> Row:
    """A table row: `got`'s errors against the raw frames' analysis."""
    epe = np.linalg.norm(got.flows[:, region[0], region[1]] - raw.flows[:, region[0], region[1]], axis=-1)
    rms_raw = np.sqrt(np.mean(raw.forces**2, axis=0))
    force_error = np.sqrt(np.mean((got.forces - raw.forces) ** 2, axis=0)) / rms_raw
    track_error = np.linalg.norm(got.tracks - raw.tracks, axis=-1)
    track_error = track_error[np.isfinite(track_error)]
    return Row(
        name,
        float(np.mean(sizes)),
        encode_ms,
        decode_ms,
        float(np.median(epe)),
        float(np.percentile(epe, 95)),
        (float(force_error[0]), float(force_error[1]), float(force_error[2])),
        float(np.median(track_error)),
        float(np.percentile(track_error, 95)),
    )


def round_trip(
    encoding: Encoding, frames_bgr: list[np.ndarray], repeats: int
) -> tuple[list[np.ndarray], list[int], float, float]:
    """Decoded frames, encoded sizes, and median encode / decode ms per frame."""
    decoded, sizes, encode_s, decode_s = [], [], [], []
    for frame in frames_bgr:
        for _ in range(repeats):
            start = time.perf_counter()
            ok, data = cv2.imencode(encoding.extension, frame, list(encoding.params))
            encode_s.append(time.perf_counter() - start)
        if not ok:
            raise RuntimeError(f"cv2.imencode failed for {encoding.name}")
        start = time.perf_counter()
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        decode_s.append(time.perf_counter() - start)
        if image is None:
            raise RuntimeError(f"cv2.imdecode failed for {encoding.name}")
        decoded.append(image)
        sizes.append(data.size)
    return decoded, sizes, 1e3 * float(np.median(encode_s)), 1e3 * float(np.median(decode_s))


def passes(row: Row, config: BenchConfig) -> bool:
    """Whether an encoding preserves the flow and force well enough, and is cheap enough to encode live."""
    return (
        row.epe_p95 < config.max_epe_p95_px
        and max(row.force_error) < config.max_force_error
        and row.encode_ms < config.max_encode_ms
    )


def format_table(rows: list[Row], config: BenchConfig) -> str:
    """The rows as a fixed-width text table."""
    header = (
        f"{'encoding':<13}{'bytes/frame':>12}{'enc ms':>8}{'dec ms':>8}{'EPE med':>9}{'EPE p95':>9}"
        f"{'fx err':>8}{'fy err':>8}{'fz err':>8}{'LK med':>8}{'LK p95':>8}  pass"
    )
    lines = [header, "-" * len(header)]
    for row in rows:
        fx, fy, fz = (100.0 * e for e in row.force_error)
        verdict = "-" if row.name == "raw" else ("yes" if passes(row, config) else "no")
        lines.append(
            f"{row.name:<13}{row.bytes_per_frame:>12,.0f}{row.encode_ms:>8.2f}{row.decode_ms:>8.2f}"
            f"{row.epe_median:>9.4f}{row.epe_p95:>9.4f}{fx:>7.2f}%{fy:>7.2f}%{fz:>7.2f}%"
            f"{row.track_median:>8.4f}{row.track_p95:>8.4f}  {verdict}"
        )
    return "\n".join(lines)


def recommend(rows: list[Row], config: BenchConfig) -> str:
    """One line: the encoding with the fewest bytes per frame among those that pass."""
    candidates = sorted(
        (row for row in rows if row.name != "raw" and passes(row, config)),
        key=lambda row: row.bytes_per_frame,
    )
    rule = (
        f"EPE p95 < {config.max_epe_p95_px} px, every force component < {100 * config.max_force_error:.0f}%,"
        f" encode < {config.max_encode_ms:.0f} ms"
    )
    if not candidates:
        return f"recommendation: none of the encodings meets {rule}; store raw frames"
    best = candidates[0]
    return (
        f"recommendation: {best.name} ({best.bytes_per_frame / 1e3:.1f} kB/frame,"
        f" {best.encode_ms:.2f} ms encode,"
        f" EPE p95 {best.epe_p95:.4f} px, worst force error {100 * max(best.force_error):.2f}%),"
        f" the smallest encoding meeting {rule}"
    )


def main(config: BenchConfig) -> None:
    """Render, round-trip, analyse and print the table and the recommendation."""
    cv2.setNumThreads(1)  # one core, as the recorder's writer thread has
    renderer = GelSightRenderer(seed=config.seed)
    rng = np.random.default_rng(config.seed)
    contacts = contact_sequence(config.reference_frames)
    frames_bgr = [cv2.cvtColor(renderer.render(contact, rng), cv2.COLOR_RGB2BGR) for contact in contacts]
    region = marker_region(renderer)

    def grey(images: list[np.ndarray]) -> list[np.ndarray]:
        return [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in images]

    raw = analyse(grey(frames_bgr), config.reference_frames, region, renderer.rest_positions)
    rows = [compare("raw", [frames_bgr[0].nbytes], 0.0, 0.0, raw, raw, region)]
    for encoding in ENCODINGS:
        decoded, sizes, encode_ms, decode_ms = round_trip(encoding, frames_bgr, config.timing_repeats)
        got = analyse(grey(decoded), config.reference_frames, region, renderer.rest_positions)
        rows.append(compare(encoding.name, sizes, encode_ms, decode_ms, got, raw, region))

    truth = np.stack(
        [renderer.marker_positions(c) - renderer.rest_positions for c in contacts[config.reference_frames :]]
    )
    raw_vs_truth = np.linalg.norm(raw.tracks - truth, axis=-1)
    raw_vs_truth = raw_vs_truth[np.isfinite(raw_vs_truth)]
    rms_raw = np.sqrt(np.mean(raw.forces**2, axis=0))

    press_fz = raw.forces[:PRESS_RAMP_FRAMES, 2]
    print(
        f"{len(raw.forces)} contact frames; reference = mean of {config.reference_frames} no-contact frames"
    )
    print(
        f"marker region x {region[1].start}..{region[1].stop}, y {region[0].start}..{region[0].stop} px;"
        f" errors vs the raw frames; force error = RMS error / RMS raw signal"
        f" (raw RMS fx {rms_raw[0]:.3f} px, fy {rms_raw[1]:.3f} px, fz {rms_raw[2]:.4f})"
    )
    print(
        f"raw fz over the press ramp: {press_fz[0]:.4f} .. {press_fz[-1]:.4f},"
        f" increasing: {'yes' if np.all(np.diff(press_fz) > 0) else 'no'}"
    )
    print(format_table(rows, config))
    print(
        f"raw LK vs ground-truth marker motion: median {np.median(raw_vs_truth):.3f} px,"
        f" p95 {np.percentile(raw_vs_truth, 95):.3f} px"
    )
    print(recommend(rows, config))


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
