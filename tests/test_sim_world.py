"""The simulated world and scripted operator: a full pick and place, contact only while gripping, and a
fragile chip that a hard grasp crushes and a light one drops."""

import time

import numpy as np
import pytest

from collect.config import ScriptedTeleopConfig
from collect.geometry import rot_z
from collect.sim.devices import SimCamera
from collect.sim.state import GRIPPER_MM_PER_UNIT, GRIPPER_OPEN, WorldSnapshot
from collect.sim.tactile import GelSightRenderer
from collect.sim.teleop import GRASP_Z, TOOL_DOWN, simulate
from collect.sim.world import (
    CHIP_SIZE,
    CRUSH_SQUEEZE_MM,
    CRUSHED_CHIP_SIZE,
    LIFT_CLEARANCE_M,
    SLIP_MM_PER_G,
    SimWorld,
)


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
    # a slow arm and a target within one command's Cartesian step (~7 mm at the TCP): stopped mid-motion
    arm = SimArm("arm", SimArmConfig(max_joint_speed=0.2), world)
    target = HOME_JOINTS + np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert arm.command_joints(target) is not None
    world.step_for_test(0.05)
    moving = world.snapshot().joints.copy()
    arm.stop()
    assert arm.command_joints(target) is None  # rejected while stopped
    held = world.step_for_test(0.5).joints
    np.testing.assert_allclose(held, moving, atol=1e-9)
    arm.resume()
    assert arm.command_joints(target) is not None
    np.testing.assert_allclose(world.step_for_test(1.0).joints, target, atol=1e-6)


def test_a_resume_while_a_stop_is_under_way_waits_for_it_so_the_rig_and_arm_agree() -> None:
    import threading

    from collect.rig import Rig
    from collect.sim.devices import SimArm

    rig = Rig()
    arm = rig.devices["arm"]
    assert isinstance(arm, SimArm)
    world = arm.world
    in_stop, release = threading.Event(), threading.Event()
    stop = arm.stop

    def slow_stop() -> None:  # an xArm's stop takes a controller round trip
        in_stop.set()
        release.wait(5)
        stop()

    arm.stop = slow_stop  # type: ignore[method-assign]
    stopping = threading.Thread(target=rig.emergency_stop)
    stopping.start()
    assert in_stop.wait(5)
    resuming = threading.Thread(target=rig.resume)
    resuming.start()
    resuming.join(0.3)
    assert resuming.is_alive()  # the operator's Release waits for the stop in flight
    release.set()
    stopping.join(5)
    resuming.join(5)
    assert rig.teleop_enabled.is_set() and not world.halted  # resumed last, and the arm agrees


def test_frames_a_busy_host_could_not_render_are_counted_and_said_apart_from_injected_drops() -> None:
    from collect.rig import Rig

    rig = Rig()
    camera = rig.devices["front"]
    assert isinstance(camera, SimCamera)
    camera.open()
    try:
        first = [camera.read().stamp.seq for _ in range(3)]
        time.sleep(0.5)  # the reader is starved: ~15 of the camera's 30 Hz deadlines pass with nothing drawn
        after = camera.read().stamp.seq
    finally:
        camera.close()
    assert after - first[-1] >= 12  # the gap shows in the frame counter, as a dropped frame does
    (note,) = camera.notes()
    assert "were never rendered: this computer is too busy to draw them at 30 Hz" in note
    counts = camera.frame_counts()
    assert counts["never rendered"] >= 12 and counts["delivered"] == 4


# ---- the fragile chip -------------------------------------------------------------------------------------


def _scripted(squeeze: float, seed: int) -> list[tuple[WorldSnapshot, str]]:
    config = ScriptedTeleopConfig(grasp_squeeze=squeeze)
    return [(snap, command.meta["phase"]) for snap, command in simulate(12.0, seed=seed, config=config)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_scripted_grasp_is_gentle_enough_and_firm_enough(seed: int) -> None:
    run = _scripted(ScriptedTeleopConfig().grasp_squeeze, seed)
    assert not any(snap.chip_crushed or snap.chip_dropped for snap, _ in run)
    assert [snap.outcome for snap, _ in run[:5]] == [None] * 5
    assert run[-1][0].outcome == "success"
    assert run[-1][0].chip_size == CHIP_SIZE


def test_a_full_close_crushes_the_chip_for_the_rest_of_the_episode() -> None:
    # squeezing the chip's whole width: the gripper commanded to 0 on the 35 mm chip, as the app's `G` key does
    run = _scripted(350.0, seed=0)
    crushed = [i for i, (snap, _) in enumerate(run) if snap.chip_crushed]
    assert crushed and run[crushed[0]][1] == "grasp"  # at the first contact
    assert all(snap.chip_crushed and snap.outcome == "crushed" for snap, _ in run[crushed[0] :])
    assert run[crushed[0]][0].chip_size == CRUSHED_CHIP_SIZE  # it lies flattened
    final = run[-1][0]
    # carried to the plate and let go there all the same: a crushed chip is never a success
    assert not final.chip_grasped
    assert np.linalg.norm(final.chip_pose[:2, 3] - final.plate_position[:2]) < final.plate_radius
    assert final.outcome == "crushed"


def test_a_barely_touching_grasp_drops_the_chip_once_lifted() -> None:
    run = _scripted(3.0, seed=0)  # 0.3 mm past contact: holds ~0.4 g, less than the chip's own weight
    grasping = [snap for snap, phase in run if phase == "grasp"]
    # touching it on the table is no drop: the table carries it
    assert any(snap.chip_grasped for snap in grasping)
    assert all(snap.outcome is None for snap in grasping)
    dropped = [i for i, (snap, _) in enumerate(run) if snap.chip_dropped]
    assert dropped and run[dropped[0]][1] == "lift"
    after = [snap for snap, _ in run[dropped[0] :]]
    assert all(snap.outcome == "dropped" and not snap.chip_grasped and snap.contact is None for snap in after)
    # it fell back onto the table: the fingers, still around it, slide over it and do not take hold again
    assert after[-1].chip_pose[2, 3] == pytest.approx(CHIP_SIZE[2] / 2)
    lifted = max(snap.chip_pose[2, 3] for snap, _ in run)
    assert lifted < CHIP_SIZE[2] / 2 + LIFT_CLEARANCE_M + 0.002


def _grip(world: SimWorld, squeeze_units: float) -> WorldSnapshot:
    """Put the TCP on the chip, tool down and yawed to it, and close to its width minus `squeeze_units`."""
    chip = world.snapshot().chip_pose
    rotation = rot_z(float(np.arctan2(chip[1, 0], chip[0, 0]))) @ TOOL_DOWN
    world.set_joint_target(world.solve_pose(np.array([chip[0, 3], chip[1, 3], GRASP_Z]), rotation))
    world.step_for_test(3.0)
    width = CHIP_SIZE[1] * 1e3 / GRIPPER_MM_PER_UNIT
    world.set_gripper_target(width - squeeze_units)
    return world.step_for_test(0.8)


def _lift(world: SimWorld, height: float) -> WorldSnapshot:
    """Raise the TCP by `height` at 6 cm/s, in 30 Hz steps as an operator would (no jerk on the chip)."""
    tcp = world.snapshot().tcp_pose
    steps = round(height / 0.002)
    for k in range(1, steps + 1):
        world.set_joint_target(world.solve_pose(tcp[:3, 3] + [0.0, 0.0, height * k / steps], tcp[:3, :3]))
        world.step_for_test(0.03)
    return world.step_for_test(0.5)


def test_crush_and_slip_thresholds_and_a_new_scene_resets_them() -> None:
    world = SimWorld(seed=3)
    gentle = _grip(world, (CRUSH_SQUEEZE_MM - 0.5) / GRIPPER_MM_PER_UNIT)  # just under the crush limit
    assert gentle.chip_grasped and not gentle.chip_crushed and world.task_outcome() is None
    world.place_scene()
    hard = _grip(world, (CRUSH_SQUEEZE_MM + 0.5) / GRIPPER_MM_PER_UNIT)  # just over it
    assert hard.chip_crushed and world.task_outcome() == "crushed"
    assert hard.chip_size == CRUSHED_CHIP_SIZE

    world.place_scene()
    fresh = world.snapshot()
    assert not fresh.chip_crushed and not fresh.chip_dropped and fresh.chip_size == CHIP_SIZE
    assert world.task_outcome() is None
    # a grip that holds well over the chip's weight keeps it; one under it lets it slip out
    assert _grip(world, 3.0 * SLIP_MM_PER_G / GRIPPER_MM_PER_UNIT).chip_grasped
    firm = _lift(world, 0.05)
    assert firm.chip_grasped and firm.chip_pose[2, 3] > 0.04
    assert world.task_outcome() is None

    world.place_scene()
    touching = _grip(world, 0.5 * SLIP_MM_PER_G / GRIPPER_MM_PER_UNIT)
    assert touching.chip_grasped and not touching.chip_dropped  # resting on the table: held, not dropped
    slipped = _lift(world, 0.05)
    assert slipped.chip_dropped and not slipped.chip_grasped and world.task_outcome() == "dropped"
    world.place_scene()
    assert not world.snapshot().chip_dropped and world.task_outcome() is None


def test_a_crushed_chip_looks_crushed() -> None:
    from collect.sim.render import CHIP_COLOR, CameraModel, SceneRenderer, front_camera_pose

    chip = np.eye(4)
    chip[:3, 3] = (0.45, 0.05, 0.003)
    renderer = SceneRenderer(CameraModel.d455_color(320, 240), static_camera=True)
    pose = front_camera_pose()
    joints = np.array([0.0, -0.452, -0.819, 0.0, 1.27, 0.0])
    whole = renderer.render(WorldSnapshot.posed(joints, gripper=850.0, chip_pose=chip), pose)
    crushed_snap = WorldSnapshot.posed(joints, gripper=850.0, chip_pose=chip, chip_crushed=True)
    crushed = renderer.render(crushed_snap, pose)
    np.testing.assert_array_equal(crushed, renderer.render(crushed_snap, pose))  # deterministic

    def orange(img: np.ndarray) -> int:
        hue = np.array(CHIP_COLOR) / max(CHIP_COLOR)
        rgb = img.astype(float) / np.maximum(img.max(axis=2, keepdims=True), 1)
        return int((np.abs(rgb - hue).max(axis=2) < 0.12).sum())

    assert orange(whole) > 20
    assert orange(crushed) == 0
