"""The simulated world and scripted operator: a full pick and place, contact only while gripping."""

import numpy as np

from collect.sim.state import GRIPPER_OPEN
from collect.sim.tactile import GelSightRenderer
from collect.sim.teleop import simulate


def test_scripted_pick_and_place_succeeds_with_contact_only_while_gripping() -> None:
    phases: list[str] = []
    contact_phases: set[str] = set()
    depths: list[float] = []
    snaps = []
    for snap, command in simulate(12.0, seed=5):
        phase = command.meta["phase"]
        if not phases or phases[-1] != phase:
            phases.append(phase)
        if snap.contact is not None:
            contact_phases.add(phase)
            depths.append(snap.contact.depth_mm)
        snaps.append(snap)
    assert phases == ["approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat", "done"]
    # the gel is pressed from the grasp until the release, never before or after
    assert contact_phases <= {"grasp", "lift", "carry", "lower", "release"}
    assert {"lift", "carry", "lower"} <= contact_phases
    assert snaps[0].contact is None and snaps[-1].contact is None
    assert 0.3 < float(np.median(depths)) <= 1.5
    final = snaps[-1]
    assert not final.chip_grasped
    assert np.linalg.norm(final.chip_pose[:2, 3] - final.plate_position[:2]) < final.plate_radius
    assert final.gripper_position == GRIPPER_OPEN
    # the chip travelled with the gripper: it was lifted well off the table on the way
    assert max(s.chip_pose[2, 3] for s in snaps) > 0.08


def test_scenes_are_randomised_per_seed() -> None:
    first = [next(iter(simulate(0.1, seed=s)))[0].chip_pose[:2, 3] for s in range(4)]
    distances = [np.linalg.norm(first[i] - first[j]) for i in range(4) for j in range(i + 1, 4)]
    assert min(distances) > 1e-3


def test_tactile_image_changes_when_and_only_when_in_contact() -> None:
    gel = GelSightRenderer(seed=0)
    rng = np.random.default_rng(0)
    reference = gel.render(None, rng).astype(np.int16)
    free: list[float] = []
    pressed: list[float] = []
    for snap, _ in simulate(12.0, seed=2):
        diff = float(np.abs(gel.render(snap.contact, rng).astype(np.int16) - reference).mean())
        (pressed if snap.contact is not None else free).append(diff)
    assert len(pressed) > 30 and len(free) > 30
    # without contact frames differ from the reference by sensor noise only
    assert max(free) < 3.0
    assert min(pressed) > 2 * max(free)


def test_emergency_stop_holds_the_arm_until_resumed() -> None:
    from collect.config import SimArmConfig
    from collect.kinematics import HOME_JOINTS
    from collect.sim.devices import SimArm
    from collect.sim.world import SimWorld

    world = SimWorld(seed=0)
    arm = SimArm("arm", SimArmConfig(), world)
    target = HOME_JOINTS + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert arm.command_joints(target) is not None
    world.step_for_test(0.1)
    moving = world.snapshot().joints.copy()
    arm.stop()
    assert arm.command_joints(target) is None  # rejected while stopped
    held = world.step_for_test(0.5).joints
    np.testing.assert_allclose(held, moving, atol=1e-9)
    arm.resume()
    assert arm.command_joints(target) is not None
    np.testing.assert_allclose(world.step_for_test(1.0).joints, target, atol=1e-6)
