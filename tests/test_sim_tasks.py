"""The sim's two chip tasks: the fragile chip looks like the easy one but hides what decides a grasp, a fixed
closure fails on it, and the touch-aware operator succeeds by feel alone; demos end soon after the verdict."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from collect.config import ScriptedTeleopConfig
from collect.geometry import rot_z
from collect.session import SessionPlan, TaskEnd, record_episodes
from collect.sim.state import GRIPPER_MM_PER_UNIT, WorldSnapshot
from collect.sim.tasks import EASY, FRAGILE, SIM_TASKS, ChipPhysics, sim_task
from collect.sim.teleop import GRASP_Z, TOOL_DOWN, ScriptedTeleop, drive, simulate
from collect.sim.world import SimWorld

THICK_SEED, THIN_SEED, CURLED_SEED = 17, 15, 1  # 42.0 mm, 30.0 mm, a rim curled up 8.4 mm (asserted below)


def _physics(seed: int) -> ChipPhysics:
    world = SimWorld()
    world.place_scene(np.random.default_rng(seed), task=FRAGILE)
    return world._physics


def _outcome(
    task: str, seed: int, config: ScriptedTeleopConfig, seconds: float = 30.0
) -> tuple[Any, list[str]]:
    phases: list[str] = []
    outcome = None
    for snap, command in simulate(seconds, seed=seed, task=task, config=config):
        if not phases or phases[-1] != command.meta["phase"]:
            phases.append(command.meta["phase"])
        outcome = snap.outcome
        if outcome is not None:
            break
    return outcome, phases


def test_the_tasks_are_chosen_by_name_and_unknown_names_get_the_easy_chip() -> None:
    assert set(SIM_TASKS) == {"pick_place_chip", "pick_place_chip_fragile"}
    assert sim_task(" pick_place_chip_fragile ") is FRAGILE
    assert sim_task("stack_cups") is EASY


def test_a_fragile_scene_looks_like_the_easy_one_and_hides_its_chip() -> None:
    easy, fragile = SimWorld(), SimWorld()
    widths = []
    for seed in range(12):
        easy.place_scene(np.random.default_rng(seed), task=EASY)
        fragile.place_scene(np.random.default_rng(seed), task=FRAGILE)
        a, b = easy.snapshot(), fragile.snapshot()
        # the same places and the same chip on every camera: only hidden physics differs
        np.testing.assert_array_equal(a.chip_pose, b.chip_pose)
        np.testing.assert_array_equal(a.plate_position, b.plate_position)
        assert a.chip_size == b.chip_size
        assert a.chip_grip_width_m == pytest.approx(0.035)
        widths.append(b.chip_grip_width_m)
    assert max(widths) - min(widths) > 0.008  # several mm across the grip
    assert _physics(THICK_SEED).grip_width_m > 0.041 and _physics(THIN_SEED).grip_width_m < 0.031
    assert _physics(CURLED_SEED).rim_rise_m > 0.006


def test_a_fixed_closure_that_suits_the_easy_chip_crushes_a_thick_fragile_one_and_cannot_hold_a_thin_one() -> (
    None
):
    fixed = ScriptedTeleopConfig(closure=300.0)  # 5 mm past the nominal 35 mm
    assert _outcome(EASY.name, THICK_SEED, fixed)[0] == "success"
    assert _outcome(FRAGILE.name, THICK_SEED, fixed)[0] == "crushed"  # 12 mm past a 42 mm chip
    outcome, phases = _outcome(FRAGILE.name, THIN_SEED, fixed)
    assert outcome is None and phases[-1] == "done"  # closed to its 30 mm width: it carried nothing


class _Blind:
    """The sim world as an operator may see it: the cameras' view (chip and plate poses, the chip's visible
    size), the arm and gripper, and the gel's contact (which the operator only renders and reduces to a virtual
    force). Reading anything else (the chip's hidden width, the verdict, whether it is held) fails the test."""

    VISIBLE = frozenset(
        {"t_ns", "joints", "tcp_pose", "gripper_position", "gripper_target", "chip_pose", "chip_size"}
        | {"plate_position", "plate_radius", "contact"}
    )

    def __init__(self, world: SimWorld) -> None:
        self._world = world

    @property
    def task(self) -> object:
        return self._world.task  # the task's name and kind are what the operator was told

    def place_scene(self, rng: np.random.Generator, *, task: object) -> None:
        self._world.place_scene(rng, task=task)  # type: ignore[arg-type]

    def snapshot(self) -> object:
        snap = self._world.snapshot()

        class View:
            def __getattr__(_, name: str) -> object:
                if name not in self.VISIBLE:
                    raise AssertionError(f"the operator read {name!r}, which no camera or sensor shows")
                return getattr(snap, name)

        return View()


def _blind_run(seed: int, seconds: float = 30.0) -> tuple[WorldSnapshot, list[str]]:
    world = SimWorld(seed=seed)
    operator = ScriptedTeleop("teleop", ScriptedTeleopConfig(), _Blind(world))  # type: ignore[arg-type]
    operator.on_episode_start(0, seed, FRAGILE.name)
    phases: list[str] = []
    for snap, command in drive(world, operator, seconds):
        if snap.outcome is not None:
            break
        if not phases or phases[-1] != command.meta["phase"]:
            phases.append(command.meta["phase"])
    return world.snapshot(), phases


@pytest.mark.parametrize("seed", [THICK_SEED, THIN_SEED, CURLED_SEED])
def test_the_touch_operator_places_any_fragile_chip_by_feel_alone(seed: int) -> None:
    final, phases = _blind_run(seed)
    assert final.outcome == "success", phases
    assert phases[:4] == ["approach", "descend", "preclose", "close"]
    if seed == CURLED_SEED:  # the first closing found no chip: open, go higher, try again
        assert phases[4] == "reopen" and phases.count("close") >= 2
    else:
        assert phases[4:7] == ["settle", "check", "lift"] and "reopen" not in phases


def _grip(world: SimWorld, squeeze_units: float) -> WorldSnapshot:
    """Put the TCP on the chip, tool down and yawed to it, and close to its true width minus `squeeze_units`."""
    snap = world.snapshot()
    yaw = float(np.arctan2(snap.chip_pose[1, 0], snap.chip_pose[0, 0]))
    target = snap.chip_pose[:3, 3].copy()
    target[2] = GRASP_Z
    world.set_joint_target(world.solve_pose(target, rot_z(yaw) @ TOOL_DOWN))
    world.step_for_test(3.0)
    world.set_gripper_target(snap.chip_grip_width_m * 1e3 / GRIPPER_MM_PER_UNIT - squeeze_units)
    return world.step_for_test(1.0)


def test_a_fragile_chip_slipping_out_near_the_table_lands_intact_and_can_be_grasped_again() -> None:
    world = SimWorld()
    world.place_scene(np.random.default_rng(THIN_SEED), task=FRAGILE)
    held = _grip(world, 1.0)  # 0.1 mm: it cannot carry the chip's weight
    assert held.chip_grasped and held.outcome is None
    lift = held.tcp_pose[:3, 3] + np.array([0.0, 0.0, 0.010])
    world.set_joint_target(world.solve_pose(lift, held.tcp_pose[:3, :3]))
    fallen = world.step_for_test(1.0)
    assert not fallen.chip_grasped and not fallen.chip_dropped and fallen.outcome is None
    world.set_gripper_target(850.0)
    world.step_for_test(1.0)
    again = _grip(world, 25.0)  # back down, 2.5 mm: held
    assert again.chip_grasped and again.outcome is None


def test_task_end_waits_the_fixed_time_after_the_verdict_and_only_with_a_judge() -> None:
    class Judge:
        can_judge = True
        verdict: str | None = None

        def task_outcome(self) -> str | None:
            return self.verdict

    judge = Judge()
    end = TaskEnd([object(), judge], after_s=1.0)
    assert not end.due(0.0)
    judge.verdict = "success"
    assert not end.due(10.0) and not end.due(10.9) and end.due(11.0)
    assert "(success)" in end.note()
    end.reset()
    judge.verdict = None
    assert not end.due(20.0)
    assert not TaskEnd([object()]).due(1e9)  # a real rig: the operator ends the episode


def test_a_recorded_demo_ends_soon_after_the_sim_decides_it(tmp_path: Path) -> None:
    plan = SessionPlan(
        out=tmp_path / "rec", episodes=1, seconds=90.0, seed=3
    )  # far longer than the task takes
    (result,) = record_episodes(plan, log=lambda _: None)
    assert result.outcome.stop_reason == "completed"
    verdict = "success" if result.outcome.success else result.outcome.notes.rpartition("(")[2].rstrip(")")
    assert f"ended 1 s after the sim decided the task ({verdict})" in result.outcome.notes
