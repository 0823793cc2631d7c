"""A CPU-cheap GelSight Mini image simulator: lit gel, 7x9 marker grid, contact shading and marker motion.

The output imitates the preprocessed sensor image (border cropped, 320x240 RGB, ~0.06 mm/px). A press of
depth d at the contact centre does three things, all with one smooth falloff s(rho) = 1 / (1 + rho^2),
rho = distance / patch radius R:

- markers move radially outward, u = k * d_px * (p - c) / R * s(rho). This is a smoothed 2-D source: its
  divergence 2 k d_px / R * s(rho)^2 is positive everywhere and concentrated under the patch, so dense flow
  from the reference to a pressed frame has div u > 0 (the virtual-force fz of TRAINING.md). Positive
  divergence everywhere needs the 1/r far field, so markers far from a press still move a little;
- markers shift along the gel's surface shear, u = shear_px * s(rho);
- the patch's photometric shading changes: a smooth bump h = d_px (1 - rho^2)^2 lit by three coloured LEDs.

Everything that does not change with the contact (illumination, imperfections, rest markers, noise tiles) is
precomputed, and the clean image of the last contact is cached, so a frame costs one fused scale-add-saturate
pass when the contact holds still and well under 2 ms when it moves.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from collect.sim.state import TactileContact

MARKER_ROWS = 7
MARKER_COLS = 9
MM_PER_PX_AT_320 = 0.06  # RIG.md: about 0.06 mm/px at 320x240

_SUBPIXEL_SHIFT = 4  # cv2 drawing works on fixed-point coordinates with this many fractional bits
_MARKER_RADIUS_AT_320 = 4.0
_MARKER_DARKNESS = 0.78  # fraction of the gel's light a marker absorbs at its centre
_RADIAL_GAIN = 0.3  # peak outward displacement = _RADIAL_GAIN / 2 * depth in px (reached at rho = 1)
_NOISE_SIGMA = 1.2  # grey levels, per channel, per pixel
_NOISE_TILES = 4
_NOISE_PAD = 16  # random offsets into a padded tile make ~4k distinct noise patterns from 4 tiles
_FLICKER_SIGMA = 0.003  # global brightness flicker, clipped to +-_FLICKER_MAX
_FLICKER_MAX = 0.008
_LIGHT_ELEVATION = math.radians(35.0)
# LED azimuths in image coordinates (x right, y down): red from the left, green lower right, blue upper right.
_LIGHT_AZIMUTHS = (math.radians(180.0), math.radians(60.0), math.radians(-60.0))
_SHADING_GAIN = 110.0  # grey levels per unit change of n . L


def _falloff(rho_sq: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + rho_sq)


class GelSightRenderer:
    """Renders GelSight Mini frames for a `TactileContact` (or none), with sensor noise and flicker.

    `seed` fixes the gel (illumination imperfections, marker placement jitter, noise tiles); the per-frame
    noise and flicker come from the `rng` passed to `render`, so a fixed seed and rng reproduce a sequence.
    """

    def __init__(self, width: int = 320, height: int = 240, *, seed: int = 0) -> None:
        if width < 64 or height < 48:
            raise ValueError(f"image {width}x{height} is too small for a 7x9 marker grid; use at least 64x48")
        self.width = width
        self.height = height
        self.mm_per_px = MM_PER_PX_AT_320 * 320.0 / width
        gel_rng = np.random.default_rng(seed)

        # Markers fill the central 80% of the image, about 32 px apart at 320x240; print and crop leave the
        # grid slightly irregular, which a tracker must not assume away.
        xs = np.linspace(0.1 * width, 0.9 * width, MARKER_COLS)
        ys = np.linspace(0.1 * height, 0.9 * height, MARKER_ROWS)
        grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        self.rest_positions: np.ndarray = grid + gel_rng.normal(0.0, 0.25, grid.shape)  # (63, 2) x, y px
        self.rest_positions.setflags(write=False)
        scale = width / 320.0
        self.marker_radii: np.ndarray = _MARKER_RADIUS_AT_320 * scale * gel_rng.uniform(0.92, 1.08, len(grid))
        self.marker_radii.setflags(write=False)
        self._fixed_radii: list[int] = (
            np.rint(self.marker_radii * (1 << _SUBPIXEL_SHIFT)).astype(int).tolist()
        )

        self._gel = self._lit_gel(gel_rng)  # (H, W, 3) float32 RGB, no markers
        self._rest_clean = self._compose(self._gel, self.rest_positions)
        self._cached_contact: TactileContact | None = None
        self._cached_clean = self._rest_clean
        self._noise = gel_rng.normal(
            0.0, _NOISE_SIGMA, (_NOISE_TILES, height + _NOISE_PAD, width + _NOISE_PAD, 3)
        ).astype(np.float32)

    def marker_positions(self, contact: TactileContact | None) -> np.ndarray:
        """Ground-truth marker centres (63, 2) in pixels (x, y), row-major over the 7x9 grid, noise-free."""
        if contact is None:
            return self.rest_positions.copy()
        return self.rest_positions + self._displacement(self.rest_positions, contact)

    def render(
        self,
        contact: TactileContact | None,
        rng: np.random.Generator,
        *,
        lighting: float | tuple[float, float, float] = 1.0,
    ) -> np.ndarray:
        """One (height, width, 3) uint8 RGB frame for `contact` (None: nothing touches the gel).

        `lighting` scales the LEDs' light relative to calibration, one gain or one per R, G, B channel (each
        channel is mostly one LED, so per-channel gains also change the brightness unevenly across the
        image). A few % off 1 over a sequence imitates the slow drift of unlocked exposure or warming LEDs,
        which flow code sees as false motion. The default leaves the frame, and the rng's draws, unchanged.
        """
        clean = self._clean(contact)
        tile, dy, dx = rng.integers((0, 0, 0), (_NOISE_TILES, _NOISE_PAD + 1, _NOISE_PAD + 1))
        noise = self._noise[tile, dy : dy + self.height, dx : dx + self.width]
        gain = 1.0 + float(np.clip(rng.normal(0.0, _FLICKER_SIGMA), -_FLICKER_MAX, _FLICKER_MAX))
        if isinstance(lighting, tuple):
            if len(lighting) != 3:
                raise ValueError(f"lighting takes one gain or three (R, G, B), got {len(lighting)}")
            clean = clean * np.asarray(lighting, np.float32)  # sensor noise is added after: it does not scale
        else:
            gain *= lighting
        # One pass: clean * gain + noise, rounded and saturated to uint8.
        return cv2.addWeighted(clean, gain, noise, 1.0, 0.0, dtype=cv2.CV_8U)

    def _clean(self, contact: TactileContact | None) -> np.ndarray:
        if contact is None:
            return self._rest_clean
        # Recorder loops render the same contact for many frames; reuse its clean image.
        if contact != self._cached_contact:
            surface = self._gel.copy()
            self._add_shading(surface, contact)
            self._cached_clean = self._compose(surface, self.marker_positions(contact))
            self._cached_contact = contact
        return self._cached_clean

    def _displacement(self, points: np.ndarray, contact: TactileContact) -> np.ndarray:
        centre = np.array([contact.center[0] * self.width, contact.center[1] * self.height])
        patch_radius = max(contact.radius * self.width, 1.0)
        offset = points - centre
        rho_sq = np.sum(offset**2, axis=-1, keepdims=True) / patch_radius**2
        falloff = _falloff(rho_sq)
        depth_px = max(contact.depth_mm, 0.0) / self.mm_per_px
        shear_px = np.asarray(contact.shear_mm) / self.mm_per_px
        return (_RADIAL_GAIN * depth_px / patch_radius) * offset * falloff + shear_px * falloff

    def _add_shading(self, surface: np.ndarray, contact: TactileContact) -> None:
        depth_px = contact.depth_mm / self.mm_per_px
        if depth_px <= 0.0:
            return
        cx, cy = contact.center[0] * self.width, contact.center[1] * self.height
        patch_radius = max(contact.radius * self.width, 1.0)
        x0, x1 = max(int(cx - patch_radius), 0), min(int(cx + patch_radius) + 2, self.width)
        y0, y1 = max(int(cy - patch_radius), 0), min(int(cy + patch_radius) + 2, self.height)
        if x0 >= x1 or y0 >= y1:
            return
        dx = (np.arange(x0, x1, dtype=np.float32) - cx)[None, :]
        dy = (np.arange(y0, y1, dtype=np.float32) - cy)[:, None]
        inside = np.maximum(1.0 - (dx**2 + dy**2) / patch_radius**2, 0.0)
        # Gradient of h = depth (1 - rho^2)^2 (zero slope at the patch edge, so no seam).
        slope = -4.0 * depth_px * inside / patch_radius**2
        hx, hy = slope * dx, slope * dy
        inv_norm = 1.0 / np.sqrt(1.0 + hx**2 + hy**2)
        region = surface[y0:y1, x0:x1]
        flat = math.sin(_LIGHT_ELEVATION)
        for channel, azimuth in enumerate(_LIGHT_AZIMUTHS):
            lx = math.cos(_LIGHT_ELEVATION) * math.cos(azimuth)
            ly = math.cos(_LIGHT_ELEVATION) * math.sin(azimuth)
            n_dot_l = (-hx * lx - hy * ly + flat) * inv_norm
            region[:, :, channel] += _SHADING_GAIN * (n_dot_l - flat)

    def _compose(self, surface: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Darkens `surface` (float32 RGB) by the marker dots at `positions`; returns a new float32 image."""
        mask = np.zeros((self.height, self.width), np.uint8)
        # Fixed-point ints converted in one numpy call: per-marker Python rounding costs more than drawing.
        centres = np.rint(positions * (1 << _SUBPIXEL_SHIFT)).astype(np.int64).tolist()
        for (x, y), radius in zip(centres, self._fixed_radii, strict=True):
            cv2.circle(mask, (x, y), radius, 255, -1, cv2.LINE_AA, _SUBPIXEL_SHIFT)
        # The dots sit under ~1 mm of gel and are seen slightly defocused: soften their edges.
        soft = cv2.GaussianBlur(mask, (5, 5), 1.0)
        transmit = 1.0 - soft.astype(np.float32) * np.float32(_MARKER_DARKNESS / 255.0)
        # cv2.multiply on a merged 3-channel mask is about twice as fast as numpy's broadcast here.
        return cv2.multiply(surface, cv2.merge((transmit, transmit, transmit)))

    def _lit_gel(self, gel_rng: np.random.Generator) -> np.ndarray:
        """The no-contact gel without markers: LED gradients, vignetting and fixed imperfections."""
        w, h = self.width, self.height
        x = (np.arange(w, dtype=np.float32) / (w - 1))[None, :]
        y = (np.arange(h, dtype=np.float32) / (h - 1))[:, None]
        gel = np.empty((h, w, 3), np.float32)
        # Each LED sits just outside the frame on its side; its colour is strongest there and fades inward.
        red = np.exp(-((x / 0.55) ** 2)) + 0.25 * np.exp(-(((y - 0.5) / 0.8) ** 2))
        green = np.exp(-(((1.0 - y) / 0.6) ** 2 + ((x - 0.7) / 0.9) ** 2))
        blue = np.exp(-((y / 0.6) ** 2 + ((x - 0.75) / 0.9) ** 2)) + 0.35 * np.exp(-(((1.0 - x) / 0.4) ** 2))
        gel[:, :, 0] = 118.0 + 70.0 * red
        gel[:, :, 1] = 128.0 + 55.0 * green
        gel[:, :, 2] = 132.0 + 60.0 * blue
        vignette = 1.0 - 0.12 * ((2 * x - 1) ** 2 + (2 * y - 1) ** 2)
        # Uneven gel thickness and coating: a faint low-frequency pattern, fixed per gel.
        coarse = gel_rng.normal(0.0, 1.0, (5, 7)).astype(np.float32)
        uneven = 1.0 + 0.025 * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        gel *= (vignette * uneven)[:, :, None]

        blemish = np.zeros((h, w), np.float32)
        scale = w / 320.0
        for _ in range(14):  # dust and bubbles: small dark specks
            centre = (int(gel_rng.uniform(0, w)), int(gel_rng.uniform(0, h)))
            radius = max(int(gel_rng.uniform(0.6, 2.2) * scale), 1)
            cv2.circle(blemish, centre, radius, float(gel_rng.uniform(0.06, 0.18)), -1, cv2.LINE_AA)
        for _ in range(2):  # scratches on the gel surface
            p0 = (int(gel_rng.uniform(0, w)), int(gel_rng.uniform(0, h)))
            p1 = (
                p0[0] + int(gel_rng.uniform(-60, 60) * scale),
                p0[1] + int(gel_rng.uniform(-40, 40) * scale),
            )
            cv2.line(blemish, p0, p1, float(gel_rng.uniform(0.04, 0.08)), 1, cv2.LINE_AA)
        gel *= (1.0 - cv2.GaussianBlur(blemish, (3, 3), 0.7))[:, :, None]
        return gel
