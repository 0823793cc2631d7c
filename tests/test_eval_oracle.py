"""The sim's oracle policy: driven chunk by chunk like a trained policy, it places the chip, or crushes it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from collect.config import SimArmConfig, SimGripperConfig
from collect.eval.oracle import OraclePolicy
from collect.geometry import rotation_6d
from collect.kinematics import JOINT_LIMITS
from collect.sim.devices import SimArm, SimGripper
from collect.sim.state import GRIPPER_OPEN, WorldSnapshot
from collect.sim.world import PHYSICS_HZ, SimWorld
from train.policy import Chunk, Observation, Policy

RATE_HZ = 30.0


def observe(snap: WorldSnapshot) -> Observation:
    """observation.state as the dataset lays it out: joints, gripper / 850, TCP position, rot6d (16,)."""
    tcp = snap.tcp_pose
    state = np.concatenate(
        [snap.joints, [snap.gripper_position / GRIPPER_OPEN], tcp[:3, 3], rotation_6d(tcp[:3, :3])]
    )
    return Observation(images={}, state=state, task="pick up the chip and place it on the plate")


@dataclass
class Rollout:
    outcome: str | None
    seconds: float
    chunks: list[Chunk] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)


def roll_out(seed: int, squeeze: float, *, execute: int = 30, seconds: float = 25.0) -> Rollout:
    """Drive the oracle synchronously at 30 Hz (physics at 100 Hz in between, on absolute tick times): ask for
    a chunk every `execute` ticks and send its first `execute` actions, as the evaluation loop does. Stops at a
    failure, or once a success has held for a second."""
    world = SimWorld(seed=seed)
    arm = SimArm("arm", SimArmConfig(), world)
    gripper = SimGripper("gripper", SimGripperConfig(), world)
    world.place_scene(np.random.default_rng(seed))
    policy = OraclePolicy(world, squeeze_units=squeeze)
    result = Rollout(None, 0.0)
    physics_steps = 0
    success_ticks = 0
    chunk = None
    for k in range(round(seconds * RATE_HZ)):
        if k % execute == 0:
            chunk = policy.predict(observe(world.snapshot()))
            result.chunks.append(chunk)
            result.phases.append(policy.phase)
        assert chunk is not None
        action = chunk.action[k % execute]
        arm.command_joints(action[:6])
        gripper.command(float(action[6]) * GRIPPER_OPEN)
        due = round((k + 1) * PHYSICS_HZ / RATE_HZ)
        world.step_for_test((due - physics_steps) / PHYSICS_HZ)
        physics_steps = due
        result.outcome, result.seconds = world.task_outcome(), (k + 1) / RATE_HZ
        if result.outcome in ("crushed", "dropped"):
            break
        success_ticks = success_ticks + 1 if result.outcome == "success" else 0
        if success_ticks > RATE_HZ:
            break
    return result


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_gentle_oracle_places_the_chip(seed: int) -> None:
    run = roll_out(seed, squeeze=40.0)
    assert run.outcome == "success", f"{run.outcome} after {run.seconds:.1f} s, phases {run.phases}"
    assert run.seconds < 15.0
    assert run.phases[0] == "approach" and run.phases[-1] == "retreat"
    for chunk in run.chunks:
        assert (chunk.action.shape, chunk.force.shape, chunk.state.shape) == ((54, 7), (54, 3), (54, 16))
        joints = chunk.action[:, :6]
        assert ((joints >= JOINT_LIMITS[:, 0]) & (joints <= JOINT_LIMITS[:, 1])).all()
        assert ((chunk.action[:, 6] >= 0.0) & (chunk.action[:, 6] <= 1.0)).all()
        # the predicted state carries the planned joints, and a TCP that stays over the table
        np.testing.assert_array_equal(chunk.state[:, :6], joints)
        assert (chunk.state[:, 9] > 0.0).all()


def test_a_hard_squeezing_oracle_crushes_the_chip() -> None:
    run = roll_out(0, squeeze=250.0)
    assert run.outcome == "crushed"
    assert run.phases[-1] in ("descend", "grasp")  # crushed the moment the fingers met the chip


@pytest.mark.parametrize("execute", [2, 54])
def test_the_oracle_replans_from_the_world_however_much_of_a_chunk_ran(execute: int) -> None:
    # asked again every other tick its pauses (settling before closing, before opening) must not restart
    run = roll_out(1, squeeze=40.0, execute=execute, seconds=15.0)
    assert run.outcome == "success", f"{run.outcome} after {run.seconds:.1f} s"


def test_the_oracle_is_a_policy_and_deterministic() -> None:
    world = SimWorld(seed=4)
    policy = OraclePolicy(world, horizon=20)
    assert isinstance(policy, Policy)
    assert policy.spec.horizon == 20 and policy.spec.views == ()
    observation = observe(world.snapshot())
    first, again = policy.predict(observation), policy.predict(observation)
    np.testing.assert_array_equal(first.action, again.action)
    assert first.action.shape == (20, 7)
    # the first targets lie a cruise step apart: 0.12 m/s at 30 Hz is 4 mm per action
    tcp = first.state[:, 7:10]
    steps = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
    assert steps.max() == pytest.approx(0.12 / RATE_HZ, rel=1e-3)
    with pytest.raises(ValueError, match="horizon"):
        OraclePolicy(world, horizon=0)
