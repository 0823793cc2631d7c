"""The simulated rig's tasks: which chip a scene holds, chosen by the episode's task name.

Both tasks are the same pick-and-place of one chip onto a plate, with the same appearance on every camera; they
differ in the chip's hidden physics, drawn per scene from the scene's seed:

- `pick_place_chip` (the easy variant): every chip is the nominal one, 35 mm across the grip, crushed 10 mm past
  first contact, held by any squeeze from ~1 mm. A fixed closure (the scripted operator's 4 mm squeeze, or one
  gripper value copied from the demonstrations) always works, so vision alone can do this task.
- `pick_place_chip_fragile` (after the paper's potato chip): what decides a grasp is invisible, as the hand
  occludes the chip when it matters. Its thickness across the grip varies by +-7 mm, so a fixed gripper closure
  crushes the thick chips and lets the thin ones slip; its crush margin (4-7 mm past contact) and its friction
  (0.4-0.8 mm of squeeze per g of load) vary; and it can only be pinched at its thin rim, which on 40% of the
  scenes curls up 6-12 mm above where a flat chip's would be, so the first grasp at the usual height closes on
  air and a lift without checking the contact carries nothing. A slip within 20 mm of the table lands the chip
  intact, so an operator who feels it go can grasp again. The chip gives way under the fingers, so the gripper's
  reported opening follows its command whether it closes on the chip or on air: only the gel tells. Only a
  touch-aware operator (one that closes until the gel reports a press, and checks the press is still there
  after lifting a few mm) succeeds on nearly every scene.

Unknown task names get the easy chip: the sim rig keeps working for a task it does not model (it is still the
chip on the table), and `SIM_TASKS` lists the ones it does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOMINAL_GRIP_WIDTH_M = 0.035  # the chip's side across the grip, as every camera sees it


@dataclass(frozen=True)
class ChipPhysics:
    """A scene's chip, as only the simulator knows it (never rendered, never given to an operator)."""

    grip_width_m: float = NOMINAL_GRIP_WIDTH_M  # its thickness across the fingers' closing axis
    crush_squeeze_mm: float = 10.0  # commanded closing past first contact that breaks it
    slip_mm_per_g: float = 0.8  # squeeze needed per g of load (weight + inertia) to hold it: lower = grippier
    # where the fingers pinch it: the easy chip anywhere the 24 mm pads span it (within 12 mm of its centre along
    # the tool's z axis); the fragile chip only at its thin rim, within `pinch_tol_m` of the pads' tips, 5 mm
    # below the TCP (where the usual grasp height puts a flat chip's rim), and its rim may curl up by
    # `rim_rise_m`, invisibly to the cameras (the hand hides it)
    pinch_z_m: float = 0.0
    pinch_tol_m: float = 0.012
    rim_rise_m: float = 0.0
    # a chip slipping out this close above where it rests lands intact and can be picked again; 0: any slip off
    # the plate is a drop (the easy variant's rule)
    fall_safe_m: float = 0.0
    # the chip gives way under the fingers (a soft, brittle chip): the gripper's motor closes on past the point
    # of contact, and the gripper reports the motor's position, so its state says nothing about a contact, a
    # miss or the chip's width; only the gel feels the chip. The easy chip is rigid: the fingers stall on it.
    yields: bool = False


@dataclass(frozen=True)
class SimTask:
    """A task the sim rig models: its name, the instruction a demo records, and how its chips are drawn."""

    name: str
    instruction: str
    fragile: bool  # draw hidden chip physics per scene (else every chip is the nominal one)

    def chip(self, rng: np.random.Generator) -> ChipPhysics:
        """The hidden chip of one scene, drawn from the scene's generator after its placement (so a seed puts
        the chip and plate at the same places in both variants)."""
        if not self.fragile:
            return ChipPhysics()
        width_m = NOMINAL_GRIP_WIDTH_M + rng.uniform(-FRAGILE_WIDTH_SPREAD_M, FRAGILE_WIDTH_SPREAD_M)
        crush = rng.uniform(*FRAGILE_CRUSH_MM)
        slip = rng.uniform(*FRAGILE_SLIP_MM_PER_G)
        curled = rng.uniform() < FRAGILE_CURLED_SHARE
        rise = rng.uniform(*FRAGILE_RIM_RISE_M) if curled else 0.0
        return ChipPhysics(
            grip_width_m=width_m,
            crush_squeeze_mm=crush,
            slip_mm_per_g=slip,
            pinch_z_m=FRAGILE_PINCH_Z_M,
            pinch_tol_m=FRAGILE_PINCH_TOL_M,
            rim_rise_m=rise,
            fall_safe_m=FRAGILE_FALL_SAFE_M,
            yields=True,
        )


# The fragile variant's ranges (fixed before any policy was trained on it; printed by bench.sim_task)
FRAGILE_WIDTH_SPREAD_M = 0.007
FRAGILE_CRUSH_MM = (4.0, 7.0)
FRAGILE_SLIP_MM_PER_G = (0.4, 0.8)
FRAGILE_CURLED_SHARE = 0.4
FRAGILE_RIM_RISE_M = (0.006, 0.012)
FRAGILE_PINCH_Z_M = 0.005
FRAGILE_PINCH_TOL_M = 0.004
FRAGILE_FALL_SAFE_M = 0.02

EASY = SimTask("pick_place_chip", "pick up the chip and place it on the plate", fragile=False)
FRAGILE = SimTask(
    "pick_place_chip_fragile",
    "pick up the fragile chip without breaking it and place it on the plate",
    fragile=True,
)
SIM_TASKS: dict[str, SimTask] = {task.name: task for task in (EASY, FRAGILE)}


def sim_task(name: str) -> SimTask:
    """The task the sim models under `name` (the easy chip for a name it does not know)."""
    return SIM_TASKS.get(name.strip(), EASY)


def task_parameters() -> dict[str, object]:
    """The fragile variant's ranges, for a benchmark's output (so a table says which task it measured)."""
    return {
        "grip_width_mm": [
            round((NOMINAL_GRIP_WIDTH_M - FRAGILE_WIDTH_SPREAD_M) * 1e3, 1),
            round((NOMINAL_GRIP_WIDTH_M + FRAGILE_WIDTH_SPREAD_M) * 1e3, 1),
        ],
        "crush_squeeze_mm": list(FRAGILE_CRUSH_MM),
        "slip_mm_per_g": list(FRAGILE_SLIP_MM_PER_G),
        "curled_share": FRAGILE_CURLED_SHARE,
        "rim_rise_mm": [FRAGILE_RIM_RISE_M[0] * 1e3, FRAGILE_RIM_RISE_M[1] * 1e3],
        "pinch_tol_mm": FRAGILE_PINCH_TOL_M * 1e3,
        "fall_safe_mm": FRAGILE_FALL_SAFE_M * 1e3,
    }
