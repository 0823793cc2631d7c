"""Which virtual-force method should the dataset use? Ground truth from the GelSight simulator.

Renders one recording with known press depth and shear: a no-contact lead-in (the reference, the mean of its
first frames as the fork does), centred presses, shear ramps along +-x and +-y, combined press and shear,
off-centre presses with shear, and contact-free frames in between. Each variant of it goes through every
method of `dataset.virtual_force`:

- clean: the simulator's noise and flicker only;
- jpeg: a JPEG round trip at the recorder's quality (q95);
- drift: LED brightness drifting slowly over the recording (a few %, unequal per colour);
- noise: extra Gaussian sensor noise;
- drift+jpeg: both, as an unlocked camera recording would be.

Reported per method and variant: Pearson r of fz with depth and of fx, fy with shear x, y (centred contacts,
and separately off-centre ones, where an off-centre press also moves the mean); sign agreement (fz > 0 when
pressed, sign of fx / fy = sign of shear when it is at least 0.05 mm); the noise floor, the RMS of each
component on contact-free frames (their truth is 0, so RMS = std plus any drift bias), also relative to the
signal of a 1 mm centred press; and frames/s of each method on one core. The default is the method that
meets every target (centred r >= 0.97 and centred signs >= 99% in every variant, >= 500 frames/s) with the
best mean correlation.

Run: .venv/bin/python -m bench.virtual_force
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import tyro

from collect.sim.state import TactileContact
from collect.sim.tactile import GelSightRenderer
from dataset.virtual_force import DEFAULT_METHOD, METHODS, Estimator, choose_reference

CENTRE = (0.5, 0.5)
CENTRED_RADIUS = 0.15
OFF_CENTRE = ((0.3, 0.33), (0.72, 0.38), (0.33, 0.7), (0.7, 0.68))
OFF_CENTRE_RADIUS = 0.1
MIN_SIGN_DEPTH_MM = 0.1  # below this a press is within the noise of some methods: no sign is asked
MIN_SIGN_SHEAR_MM = 0.05
PRESS_MM = 1.0  # the press whose fz scales the noise floor


@dataclass(frozen=True)
class BenchConfig:
    """What to render and what a default must achieve."""

    seed: int = 0  # gel, noise and contact seed
    reference_frames: int = 10  # no-contact lead-in frames averaged into the reference (the fork uses 10)
    jpeg_quality: int = 95  # the recorder stores tactile frames as JPEG at this quality
    drift: float = 0.04  # LED brightness change from the first to the last frame (red; green, blue less)
    extra_noise: float = 3.0  # grey levels of added sensor noise in the "noise" variant
    timing_repeats: int = 3  # passes over the clean recording when timing; the fastest is reported
    min_correlation: float = 0.97  # the targets for the default, on centred contacts ...
    min_sign_agreement: float = 0.99
    min_fps: float = 500.0  # ... and its speed on one core

    def __post_init__(self) -> None:
        if self.reference_frames < 1:
            raise ValueError("reference_frames must be at least 1: the flow needs a no-contact reference")
        if not 0 < self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")


@dataclass(frozen=True)
class Recording:
    """Contacts and their labels, frame by frame; group says which statistics a frame belongs to."""

    contacts: list[TactileContact | None]
    group: np.ndarray  # (F,) str: "reference", "free", "centred" or "off-centre"
    depth: np.ndarray  # (F,) mm
    shear: np.ndarray  # (F, 2) mm, x right, y down


def _press(
    depth: float, shear: tuple[float, float], centre: tuple[float, float], radius: float
) -> TactileContact:
    return TactileContact(float(depth), (float(shear[0]), float(shear[1])), centre, radius)


def recording(reference_frames: int) -> Recording:
    """The labelled contact sequence: lead-in, centred ramps, off-centre ramps, free frames in between."""
    segments: list[tuple[str, list[TactileContact | None]]] = [("reference", [None] * reference_frames)]
    free: list[TactileContact | None] = [None] * 5
    ramp = np.linspace(0.0, 1.0, 9)[1:]
    centred: list[TactileContact | None] = [
        _press(d, (0.0, 0.0), CENTRE, CENTRED_RADIUS) for d in np.linspace(0.05, 1.5, 16)
    ]
    for axis in (0, 1):
        for sign in (1.0, -1.0):
            shear: np.ndarray = np.zeros((len(ramp), 2))
            shear[:, axis] = sign * 0.3 * ramp
            centred += [_press(1.0, (s[0], s[1]), CENTRE, CENTRED_RADIUS) for s in shear]
    angles = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    centred += [
        _press(0.5 + 0.4 * np.sin(a / 2), (0.2 * np.cos(a), 0.2 * np.sin(a)), CENTRE, CENTRED_RADIUS)
        for a in angles
    ]
    segments += [("free", free), ("centred", centred), ("free", free)]
    for index, centre in enumerate(OFF_CENTRE):
        sign = 1.0 if index % 2 == 0 else -1.0
        off: list[TactileContact | None] = [
            _press(d, (0.0, 0.0), centre, OFF_CENTRE_RADIUS) for d in np.linspace(0.1, 1.2, 6)
        ]
        off += [_press(1.2, (sign * 0.25 * t, 0.0), centre, OFF_CENTRE_RADIUS) for t in ramp[1::2]]
        off += [_press(1.2, (0.0, -sign * 0.25 * t), centre, OFF_CENTRE_RADIUS) for t in ramp[1::2]]
        segments += [("off-centre", off), ("free", free)]

    contacts: list[TactileContact | None] = []
    groups: list[str] = []
    for name, segment in segments:
        contacts += segment
        groups += [name] * len(segment)
    depth = np.array([0.0 if c is None else c.depth_mm for c in contacts])
    shear = np.array([(0.0, 0.0) if c is None else c.shear_mm for c in contacts])
    return Recording(contacts, np.array(groups), depth, shear)


def render_variants(
    renderer: GelSightRenderer, labelled: Recording, config: BenchConfig
) -> dict[str, list[np.ndarray]]:
    """The recording's RGB frames in each variant; drift variants rendered with the same noise draws."""

    def rendered(drift: float) -> list[np.ndarray]:
        rng = np.random.default_rng(config.seed)
        count = len(labelled.contacts)
        frames = []
        for index, contact in enumerate(labelled.contacts):
            t = index / (count - 1)
            # Unequal per LED, so the grey image brightens unevenly, not by one gain.
            lighting = (1.0 + drift * t, 1.0 + 0.6 * drift * t, 1.0 + 0.3 * drift * t)
            frames.append(renderer.render(contact, rng, lighting=lighting if drift else 1.0))
        return frames

    def jpeg(frames: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for frame in frames:
            ok, data = cv2.imencode(
                ".jpg",
                cv2.cvtColor(frame, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality],
            )
            if not ok:
                raise RuntimeError("cv2.imencode failed")
            decoded = cv2.imdecode(data, cv2.IMREAD_COLOR)
            if decoded is None:
                raise RuntimeError("cv2.imdecode failed")
            out.append(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB))
        return out

    noise_rng = np.random.default_rng(config.seed + 1)
    clean, drifting = rendered(0.0), rendered(config.drift)
    noisy = [
        np.clip(f + noise_rng.normal(0.0, config.extra_noise, f.shape), 0, 255).round().astype(np.uint8)
        for f in clean
    ]
    return {
        "clean": clean,
        f"jpeg q{config.jpeg_quality}": jpeg(clean),
        f"drift {100 * config.drift:.0f}%": drifting,
        f"noise s{config.extra_noise:g}": noisy,
        "drift+jpeg": jpeg(drifting),
    }


@dataclass(frozen=True)
class Score:
    """One method on one variant."""

    centred_r: tuple[float, float, float]  # r(fz, depth), r(fx, shear x), r(fy, shear y)
    off_centre_r: tuple[float, float, float]
    centred_sign: float  # fraction of sign checks passed
    off_centre_sign: float
    floor: tuple[float, float, float]  # RMS of fx, fy (px), fz on contact-free frames
    press_fz: float  # fz of the centred press nearest PRESS_MM

    @property
    def relative_floor(self) -> float:
        """fz's noise floor as a fraction of a 1 mm press."""
        return self.floor[2] / self.press_fz if self.press_fz > 0 else float("inf")


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    if not (np.all(np.isfinite(a)) and np.std(a) > 0 and np.std(b) > 0):
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def _correlations(forces: np.ndarray, depth: np.ndarray, shear: np.ndarray) -> tuple[float, float, float]:
    return (
        _pearson(forces[:, 2], depth),
        _pearson(forces[:, 0], shear[:, 0]),
        _pearson(forces[:, 1], shear[:, 1]),
    )


def _sign_agreement(forces: np.ndarray, depth: np.ndarray, shear: np.ndarray) -> float:
    checks = [forces[depth >= MIN_SIGN_DEPTH_MM, 2] > 0]
    for axis in (0, 1):
        large = np.abs(shear[:, axis]) >= MIN_SIGN_SHEAR_MM
        checks.append(np.sign(forces[large, axis]) == np.sign(shear[large, axis]))
    passed = np.concatenate(checks)
    return float(np.mean(passed)) if len(passed) else float("nan")


def score(forces: np.ndarray, labelled: Recording) -> Score:
    """Correlations, signs and noise floor of one method's forces (F, 3) on one variant."""
    centred, off = labelled.group == "centred", labelled.group == "off-centre"
    free = labelled.group == "free"
    press_index = np.flatnonzero(centred & (np.abs(labelled.shear).sum(axis=1) == 0))
    nearest = press_index[np.argmin(np.abs(labelled.depth[press_index] - PRESS_MM))]
    floor = np.sqrt(np.mean(forces[free] ** 2, axis=0))
    return Score(
        _correlations(forces[centred], labelled.depth[centred], labelled.shear[centred]),
        _correlations(forces[off], labelled.depth[off], labelled.shear[off]),
        _sign_agreement(forces[centred], labelled.depth[centred], labelled.shear[centred]),
        _sign_agreement(forces[off], labelled.depth[off], labelled.shear[off]),
        (float(floor[0]), float(floor[1]), float(floor[2])),
        float(forces[nearest, 2]),
    )


def frames_per_second(method: str, frames: list[np.ndarray], reference: np.ndarray, repeats: int) -> float:
    """Frames/s of `Estimator(reference, method)` over `frames`, one thread; the best of `repeats` passes."""
    estimator = Estimator(reference, method=method)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for frame in frames:
            estimator(frame)
        best = min(best, time.perf_counter() - start)
    return len(frames) / best


def meets_targets(scores: dict[str, Score], fps: float, config: BenchConfig) -> bool:
    """Whether a method reaches the issue's targets in every variant."""
    return fps >= config.min_fps and all(
        min(s.centred_r) >= config.min_correlation and s.centred_sign >= config.min_sign_agreement
        for s in scores.values()
    )


def accuracy(scores: dict[str, Score]) -> float:
    """Mean of every correlation, centred and off-centre, over the variants: the tie-breaker."""
    return float(np.mean([[*s.centred_r, *s.off_centre_r] for s in scores.values()]))


def format_table(results: dict[str, dict[str, Score]], fps: dict[str, float]) -> str:
    """Accuracy and noise floor per method and variant, then speed."""
    header = (
        f"{'method':<8}{'variant':<12}|{'r fz':>7}{'r fx':>7}{'r fy':>7}{'sign':>6} |{'r fz':>7}{'r fx':>7}"
        f"{'r fy':>7}{'sign':>6} |{'fx px':>8}{'fy px':>8}{'fz':>9}{'fz/1mm':>8}"
    )
    title = (
        f"{'':<20}|{'centred contacts':^27} |{'off-centre contacts':^27} |{'contact-free RMS (floor)':^33}"
    )
    lines = [title, header, "-" * len(header)]
    for method, scores in results.items():
        for variant, s in scores.items():
            lines.append(
                f"{method:<8}{variant:<12}|"
                + "".join(f"{r:>7.3f}" for r in s.centred_r)
                + f"{100 * s.centred_sign:>5.0f}% |"
                + "".join(f"{r:>7.3f}" for r in s.off_centre_r)
                + f"{100 * s.off_centre_sign:>5.0f}% |"
                f"{s.floor[0]:>8.4f}{s.floor[1]:>8.4f}{s.floor[2]:>9.5f}{100 * s.relative_floor:>7.2f}%"
            )
    lines.append("")
    lines.append(
        f"{'method':<8}{'ms/frame':>9}{'frames/s/core':>15}{'fz @ 1 mm':>11}{'mean r':>8}{'worst fz/1mm':>14}"
    )
    for method, rate in fps.items():
        scores = results[method]
        worst_floor = max(s.relative_floor for s in scores.values())
        lines.append(
            f"{method:<8}{1e3 / rate:>9.2f}{rate:>15.0f}{scores['clean'].press_fz:>11.4f}"
            f"{accuracy(scores):>8.3f}{100 * worst_floor:>13.2f}%"
        )
    return "\n".join(lines)


def choose_default(results: dict[str, dict[str, Score]], fps: dict[str, float], config: BenchConfig) -> str:
    """The method meeting every target with the best mean correlation (else the most accurate one)."""
    passing = [m for m in results if meets_targets(results[m], fps[m], config)]
    pool = passing or list(results)
    return max(pool, key=lambda m: (accuracy(results[m]), fps[m]))


def reference_check(renderer: GelSightRenderer, seed: int) -> str:
    """choose_reference on an episode that starts pressed, holds, releases and presses again."""
    rng = np.random.default_rng(seed + 2)
    contacts: list[TactileContact | None] = [_press(0.9, (0.05, 0.0), CENTRE, CENTRED_RADIUS)] * 30
    contacts += [_press(d, (0.0, 0.0), CENTRE, CENTRED_RADIUS) for d in np.linspace(0.8, 0.1, 6)]
    contacts += [None] * 12
    contacts += [_press(d, (0.0, 0.0), (0.4, 0.6), 0.12) for d in np.linspace(0.1, 1.2, 30)]
    frames = [renderer.render(contact, rng) for contact in contacts]
    start = time.perf_counter()
    choice = choose_reference(frames)
    elapsed = time.perf_counter() - start
    free = all(contacts[i] is None for i in choice.indices)
    return (
        f"choose_reference on {len(frames)} frames starting pressed (free frames 36..47):"
        f" {'contact-free' if free else 'NOT contact-free'}, {elapsed:.2f} s: {choice.reason}"
    )


def main(config: BenchConfig) -> None:
    """Render, estimate with every method on every variant, print the tables and the default."""
    cv2.setNumThreads(1)  # frames/s per core; also what a converter worker gets
    renderer = GelSightRenderer(seed=config.seed)
    labelled = recording(config.reference_frames)
    variants = render_variants(renderer, labelled, config)
    results: dict[str, dict[str, Score]] = {}
    fps: dict[str, float] = {}
    for method in METHODS:
        results[method] = {}
        for variant, frames in variants.items():
            reference = np.mean(frames[: config.reference_frames], axis=0).round().astype(np.uint8)
            estimator = Estimator(reference, method=method)
            forces = np.stack([estimator(frame) for frame in frames])
            results[method][variant] = score(forces, labelled)
        clean = variants["clean"]
        reference = np.mean(clean[: config.reference_frames], axis=0).round().astype(np.uint8)
        fps[method] = frames_per_second(method, clean, reference, config.timing_repeats)

    counts = {g: int(np.sum(labelled.group == g)) for g in ("centred", "off-centre", "free")}
    print(
        f"{len(labelled.contacts)} frames 320x240: {counts['centred']} centred, {counts['off-centre']} off-centre,"
        f" {counts['free']} contact-free, reference = mean of the first {config.reference_frames};"
        f" one thread (cv2.setNumThreads(1))"
    )
    print(format_table(results, fps))
    winner = choose_default(results, fps, config)
    passing = [m for m in METHODS if meets_targets(results[m], fps[m], config)]
    rule = (
        f"centred r >= {config.min_correlation}, signs >= {100 * config.min_sign_agreement:.0f}% in every"
        f" variant, >= {config.min_fps:.0f} frames/s"
    )
    print(f"meeting every target ({rule}): {', '.join(passing) or 'none'}")
    worst = min(min(s.centred_r) for s in results[winner].values())
    print(
        f"default: {winner} (mean r {accuracy(results[winner]):.3f} over all variants, worst centred r"
        f" {worst:.3f}, {fps[winner]:.0f} frames/s/core)"
        + ("" if winner == DEFAULT_METHOD else f"; dataset.virtual_force.DEFAULT_METHOD is {DEFAULT_METHOD}!")
    )
    print(reference_check(renderer, config.seed))


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
