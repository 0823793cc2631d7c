"""The touch-aware scripted operator of the fragile chip: it grasps by feel, as the paper's VTAM policy does.

It acts only on what a policy could also observe: the chip and plate where the cameras show them, the arm's and
gripper's measured state, and the virtual force of its own GelSight image (rendered from the gel's contact as
the simulated sensor renders it, reduced by `dataset.virtual_force` against a no-contact reference). It never
reads the chip's hidden physics (thickness, crush margin, friction, rim height).

The grasp: open fingers over the chip, down to the usual grasp height, close quickly to just wider than any chip
can be, then slowly until the gel's press (fz) reaches a target that is safe for every chip; hold, lift a few mm
and check the press is still there. No press by the time the fingers are narrower than any chip means they
closed on air (the rim curls up out of reach): open, go up a few mm and try again. A press lost on the lift means
the chip slipped back onto the table: open and grasp it again, a little firmer. Then carry, place, release.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from collect.sim.state import GRIPPER_OPEN, TactileContact
from collect.sim.tactile import GelSightRenderer
from dataset.virtual_force import Estimator

if TYPE_CHECKING:
    from collect.sim.world import SimWorld

# gel press depth per mm of squeeze past contact, as the simulated gel responds (collect.sim.world): an operator
# learns this feel once, on any object, so it is calibration, not knowledge of the chip in hand
_PRESS_AT_CONTACT_MM, _PRESS_MM_PER_SQUEEZE_MM, _SHEAR_MM_PER_G = 0.08, 0.25, 0.15
TARGET_SQUEEZE_MM = (
    2.5  # the press the grasp closes to: under the most fragile chip's 4 mm, holds the slipperiest
)
CONTACT_SQUEEZE_MM = 0.3  # a press this firm (or firmer) counts as touching
FIRMER_SQUEEZE_MM = 0.5  # added to the target after a slip
MAX_SQUEEZE_MM = 3.5
PRECLOSE_UNITS = 470.0  # close fast to 47 mm: wider than the thickest chip (42 mm)
CLOSE_UNITS_PER_TICK = 4.0  # then 0.4 mm a tick (12 mm/s) while feeling for the press
AIR_UNITS = 240.0  # fingers this close (24 mm, narrower than the thinnest chip) with no press: closed on air
RISE_PER_RETRY_M = 0.004  # a grasp on air tries again this much higher (a curled rim)
MAX_ATTEMPTS = 6
LIFT_CHECK_M = 0.006  # lift this far and check the press is still there before carrying
ARRIVED_M = 0.003  # the arm counts as at a waypoint this close to it
# where a grasp at the usual height presses the gel: 5 mm below the TCP along the pad, which spans 24 mm of the
# image's height (collect.sim.world); the feel is calibrated there
_USUAL_CONTACT = (0.5, 0.5 + 0.005 / 0.024)


class TouchSense:
    """The operator's sense of touch: the virtual force (fx, fy, fz) of the gel's current contact."""

    def __init__(self, *, seed: int = 0, width: int = 320, height: int = 240) -> None:
        self._renderer = GelSightRenderer(width, height, seed=seed)
        self._rng = np.random.default_rng(seed + 1)
        self._estimator = Estimator(self._renderer.render(None, self._rng))

    def force(self, contact: TactileContact | None) -> np.ndarray:
        """(3,) fx, fy, fz of the frame the sensor shows for `contact` (zeros-ish without contact)."""
        force = self._estimator(self._renderer.render(contact, self._rng))
        return np.nan_to_num(force, nan=0.0)  # too few markers tracked: no reading, as no contact

    def press_for(self, squeeze_mm: float) -> float:
        """The fz a centred press of `squeeze_mm` past contact reads (the calibration of the feel)."""
        depth = _PRESS_AT_CONTACT_MM + _PRESS_MM_PER_SQUEEZE_MM * squeeze_mm
        contact = TactileContact(depth_mm=depth, shear_mm=(0.0, 0.0), center=_USUAL_CONTACT, radius=0.22)
        return float(self._estimator(self._renderer.render(contact, np.random.default_rng(0)))[2])

    def weight_shear(self) -> float:
        """|(fx, fy)| a held chip's weight (1 g, pulling along the pad) reads at the target press."""
        depth = _PRESS_AT_CONTACT_MM + _PRESS_MM_PER_SQUEEZE_MM * TARGET_SQUEEZE_MM
        contact = TactileContact(
            depth_mm=depth, shear_mm=(0.0, _SHEAR_MM_PER_G), center=_USUAL_CONTACT, radius=0.22
        )
        return float(np.hypot(*self._estimator(self._renderer.render(contact, np.random.default_rng(0)))[:2]))


class TouchGrasp:
    """The grasp by feel as a state machine, ticked at the control rate by `ScriptedTeleop`.

    `step(...)` returns (TCP waypoint or None to hold, gripper target, phase); the caller moves its target toward
    the waypoint at its speed and reports whether the arm arrived.
    """

    def __init__(self, world: SimWorld, sense: TouchSense, *, grasp_z: float, carry_z: float) -> None:
        self.world = world
        self.sense = sense
        self.grasp_z = grasp_z
        self.carry_z = carry_z
        self.target_fz = sense.press_for(TARGET_SQUEEZE_MM)
        self.contact_fz = sense.press_for(CONTACT_SQUEEZE_MM)
        self.weight_shear = sense.weight_shear()
        self.squeeze_mm = TARGET_SQUEEZE_MM
        self.attempt = 0
        self.rise_m = 0.0
        self.phase = "approach"
        self.gripper = GRIPPER_OPEN
        self._hold_ticks = 0
        self.fz = 0.0  # the latest press read, for logs and tests
        self.shear = 0.0  # ... and the latest |(fx, fy)|
        self.done = False  # the chip is held and checked: carry it
        self.failed = False  # out of attempts

    def _press(self) -> float:
        force = self.sense.force(self.world.snapshot().contact)
        self.fz, self.shear = float(force[2]), float(np.hypot(force[0], force[1]))
        return self.fz

    def again(self, *, higher: bool) -> None:
        """Open and grasp again: higher after closing on air, firmer after a slip."""
        self.attempt += 1
        if self.attempt >= MAX_ATTEMPTS:
            self.failed = True
        if higher:
            self.rise_m += RISE_PER_RETRY_M
        else:
            self.squeeze_mm = min(MAX_SQUEEZE_MM, self.squeeze_mm + FIRMER_SQUEEZE_MM)
            self.target_fz = self.sense.press_for(self.squeeze_mm)
        self.phase, self.gripper = "reopen", GRIPPER_OPEN

    def step(
        self, chip_xy: np.ndarray, tcp: np.ndarray, gripper_position: float
    ) -> tuple[np.ndarray | None, float, str]:
        """One control tick: where to go and how far to close, from where the arm is and the gel's press."""
        grasp = np.array([chip_xy[0], chip_xy[1], self.grasp_z + self.rise_m])
        hover = np.array([chip_xy[0], chip_xy[1], self.grasp_z + self.rise_m + 0.04])
        lifted = grasp + np.array([0.0, 0.0, LIFT_CHECK_M])
        waypoint = {"approach": hover, "descend": grasp, "check": lifted}.get(self.phase)
        arrived = waypoint is not None and float(np.linalg.norm(tcp - waypoint)) < ARRIVED_M
        phase = self.phase
        if phase == "approach":
            if arrived:
                self.phase = "descend"
            return hover, GRIPPER_OPEN, phase
        if phase == "descend":
            if arrived:
                self.phase, self.gripper = "preclose", PRECLOSE_UNITS
            return grasp, GRIPPER_OPEN, phase
        if phase == "preclose":
            if gripper_position <= PRECLOSE_UNITS + 5.0 or self._press() >= self.contact_fz:
                self.phase = "close"
            return grasp, self.gripper, phase
        if phase == "close":
            press = self._press()
            if press >= self.target_fz:
                self.phase, self._hold_ticks = "settle", 9  # 0.3 s for the grip to settle
            elif self.gripper <= AIR_UNITS:
                self.again(higher=True)  # nothing to feel where a chip must be: the rim is higher
            else:
                self.gripper -= CLOSE_UNITS_PER_TICK
            return grasp, self.gripper, phase
        if phase == "settle":
            self._hold_ticks -= 1
            if self._hold_ticks <= 0:
                self.phase = "check"
            return grasp, self.gripper, phase
        if phase == "check":
            if arrived:
                # the press is still there a few mm up: the fingers carry the chip (in this sim the gel's shear
                # carries the chip's weight whenever it is held, on the table too, so it tells nothing here)
                if self._press() >= 0.5 * self.target_fz:
                    self.done = True
                    self.phase = "lift"
                else:
                    self.again(higher=False)  # it slipped back onto the table
            return lifted, self.gripper, phase
        if phase == "reopen":
            if gripper_position >= GRIPPER_OPEN - 20.0:
                self.phase = "approach"  # up, over the chip where the cameras now show it, and down again
            return None, GRIPPER_OPEN, phase
        return None, self.gripper, phase

    def holding(self) -> bool:
        """Whether the gel still feels the chip (while carrying: a press of at least half the target)."""
        return self._press() >= 0.5 * self.target_fz
