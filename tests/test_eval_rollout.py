"""Rollout: the pilot runs a policy's chunks at the control rate; trials on the sim rig are recorded and scored."""

from __future__ import annotations

import concurrent.futures
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from collect.devices import ArmState, Frame, GripperState, Stamp, TeleopCommand
from collect.eval.protocol import EvalPlan, TrialControl, run_evaluation
from collect.eval.results import results, trials_from_folders
from collect.eval.rollout import FrameSource, Pilot, observation_state
from collect.kinematics import DEFAULT_WORKSPACE, HOME_JOINTS, JOINT_LIMITS, tcp_pose
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.rig import Rig
from dataset.episode import read_episode
from tests.policies import Still
from train.policy import Chunk, Observation, PolicySpec

SPEC = PolicySpec(
    views=("front",), memory_frames=2, memory_stride=3, horizon=10, checkpoint="fake/step_000001"
)
SETTINGS = RecorderSettings(min_free_bytes=1 << 26)


class Scripted:
    """A policy whose chunk k moves joint 1 to k + step/100 rad (so the executed step shows in the action)."""

    spec = SPEC

    def __init__(self, *, delay_s: float = 0.0, fail_at: int | None = None, shape: int = 7) -> None:
        self.delay_s, self.fail_at, self.shape = delay_s, fail_at, shape
        self.observations: list[Observation] = []
        self.gate = threading.Event()
        self.gate.set()

    def predict(self, observation: Observation) -> Chunk:
        self.gate.wait(5)
        time.sleep(self.delay_s)
        k = len(self.observations)
        self.observations.append(observation)
        if self.fail_at is not None and k >= self.fail_at:
            raise ConnectionError("the policy server went away")
        action = np.zeros((SPEC.horizon, self.shape))
        action[:, 0] = k + np.arange(SPEC.horizon) / 100
        if self.shape == 7:
            action[:, 6] = 0.5
        return Chunk(
            action, np.zeros((SPEC.horizon, 3)), np.zeros((SPEC.horizon, 16)), latency_s=self.delay_s
        )


def _arm() -> ArmState:
    pose = tcp_pose(HOME_JOINTS)
    return ArmState(Stamp(0, 0, 0), HOME_JOINTS.copy(), np.zeros(6), pose[:3, 3], pose[:3, :3])


def _drive(pilot: Pilot, ticks: int, *, wait: bool = True) -> list[TeleopCommand]:
    """Control ticks as the rig runs them; with `wait`, each tick lets a pending chunk finish first."""
    out: list[TeleopCommand] = []
    for _ in range(ticks):
        if wait and pilot._pending is not None:
            concurrent.futures.wait([pilot._pending], timeout=5)
        out.append(pilot.next_command(_arm(), GripperState(Stamp(0, 0, 0), 850.0, 850.0), 0))
    return out


def _joint1(command: TeleopCommand) -> float:
    assert command.joints is not None and "hold" not in command.meta
    return float(command.joints[0])


def _holds(commands: list[TeleopCommand], why: str = "waiting") -> bool:
    """Every command holds the arm (for `why`), at one target."""
    first = np.asarray(commands[0].joints)
    return all(c.meta.get("hold") == why and np.array_equal(np.asarray(c.joints), first) for c in commands)


def _frames() -> tuple[list[int], FrameSource]:
    count = [0]

    def latest(stream: str) -> Frame:
        count[0] += 1
        return Frame(Stamp(0, 0, count[0]), np.full((4, 4, 3), count[0] % 256, np.uint8))

    return count, latest


def test_the_pilot_executes_each_chunk_from_the_tick_its_observation_was_taken() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=4 / 30)  # a new chunk every 4 ticks
    commands = _drive(pilot, 12)
    assert _holds(commands[:1])  # tick 1 asks; the arm holds where it is until the chunk is there
    np.testing.assert_allclose(commands[0].joints, HOME_JOINTS)  # type: ignore[arg-type]
    first = commands[1]
    assert first is not None and first.joints is not None and first.source == "policy"
    # tick 1 asks and (waiting) gets chunk 0 at tick 2: its step 1 is due then, then steps 2, 3, 4 ...
    joint1 = [_joint1(c) for c in commands[1:]]
    assert joint1[:4] == pytest.approx([0.01, 0.02, 0.03, 0.04])
    assert joint1[4] == pytest.approx(1.01)  # chunk 1 was asked at tick 5 and answers from step 1 at tick 6
    assert first.gripper == pytest.approx(425.0)  # the gripper column is the opening / 850
    # the observation: 2 memory frames 3 ticks apart, then the current one, oldest first; the state as
    # the converter writes it
    obs = policy.observations[2]  # asked at tick 9
    assert obs.images["front"].shape == (3, 4, 4, 3) and obs.task == "pick"
    values = obs.images["front"][:, 0, 0, 0].astype(int)
    assert np.diff(values).tolist() == [3, 3]
    np.testing.assert_allclose(
        obs.state, observation_state(_arm(), GripperState(Stamp(0, 0, 0), 850.0, 850.0))
    )
    assert obs.state[6] == 1.0 and obs.state.shape == (16,)
    assert pilot.stats.chunks >= 2 and pilot.stats.ticks >= 10


def test_a_slow_policy_starts_its_chunk_late_and_the_arm_holds_meanwhile() -> None:
    policy = Scripted()
    policy.gate.clear()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=1.0)
    held = _drive(pilot, 5, wait=False)
    assert _holds(held) and pilot.stats.held_ticks == 5  # nothing to execute: the arm holds
    policy.gate.set()
    assert pilot._pending is not None
    pilot._pending.result(timeout=5)
    command = pilot.next_command(_arm(), None, 0)
    assert command is not None and command.joints is not None
    assert command.joints[0] == pytest.approx(0.05)  # asked at tick 1, arrived for tick 6: step 5
    policy.gate.clear()  # the next chunk (asked early, as this one runs low) does not come in time
    rest = _drive(pilot, 6, wait=False)
    assert [_joint1(c) for c in rest[:4]] == pytest.approx([0.06, 0.07, 0.08, 0.09])
    assert _holds(rest[4:]) and rest[4].joints[0] == pytest.approx(0.09)  # type: ignore[index]  # the last target


def test_a_policy_slower_than_its_chunk_makes_the_arm_hold_still_while_it_thinks() -> None:
    policy = Scripted()
    policy.gate.clear()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=1.0)
    assert _holds(_drive(pilot, 12, wait=False))
    policy.gate.set()
    concurrent.futures.wait([pilot._pending], timeout=5)  # type: ignore[list-item]
    # the chunk arrives 12 ticks after its observation, later than its 10 actions last: it is dropped, and
    # from now on each observation is taken with the arm still and its chunk runs from the first action
    assert _holds([pilot.next_command(_arm(), None, 0)]) and pilot.stats.blocking
    commands = _drive(pilot, 12)
    joint1 = [_joint1(c) for c in commands if "hold" not in c.meta]
    assert joint1[:10] == pytest.approx(1.0 + np.arange(10) / 100)
    assert _holds(commands[10:11])  # all 10 done: the arm holds while the next chunk is computed
    assert "blocking" in pilot.stats.summary()


def test_pause_drops_the_chunk_and_resume_asks_afresh() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=1.0)
    _drive(pilot, 3)
    pilot.pause()
    paused = _drive(pilot, 3)
    assert _holds(paused, "paused") and paused[0].joints[0] == pytest.approx(0.02)  # type: ignore[index]
    pilot.resume()
    commands = _drive(pilot, 3)
    assert _holds(commands[:1])  # asks afresh ...
    assert _joint1(commands[1]) == pytest.approx(1.01)
    assert len(policy.observations) == 2


def test_a_failing_or_malformed_policy_raises_out_of_the_control_tick() -> None:
    _, frames = _frames()
    pilot = Pilot(Scripted(fail_at=0), SPEC, frames, task="pick")
    with pytest.raises(RuntimeError, match="server went away"):
        _drive(pilot, 3)
    assert pilot.error is not None
    pilot = Pilot(Scripted(shape=10), SPEC, frames, task="pick")
    with pytest.raises(RuntimeError, match=r"\(H, 7\)"):
        _drive(pilot, 3)


def test_trials_on_the_sim_rig_are_recorded_as_evaluation_episodes(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    plan = EvalPlan(out=out, trials=2, seconds=1.5, seed=7, label="still")
    done = run_evaluation(plan, Still(views=("front", "tactile")), settings=SETTINGS, log=lambda line: None)
    assert [r.seed for r in done] == [7, 8] and all(r.success is False for r in done)
    sidecar = read_sidecar(done[0].episode.path)
    assert sidecar is not None
    extra = sidecar["episode"]["extra"]
    assert extra["kind"] == "eval" and extra["checkpoint"] == "still/step_000000" and extra["seed"] == "7"
    assert "sim: not placed in time" in sidecar["outcome"]["notes"]
    (row,) = results(trials_from_folders([out]))
    assert (row.checkpoint, row.successes, row.trials) == ("still/step_000000 (still)", 0, 2)
    assert "0/2" in (out / "results.md").read_text()
    assert (out / "results.csv").read_text().splitlines()[1].startswith("still/step_000000 (still),")
    episode = read_episode(done[0].episode.path)
    assert len(episode.teleop["sent_joints"]) > 20  # the policy's actions are the episode's teleop stream
    assert done[0].stats.chunks >= 1 and done[0].stats.control_hz == pytest.approx(30.0, rel=0.2)


def _assert_within_safety_limits(path: Path) -> None:
    """Every joint target the arm was sent lies in the joint limits and puts the TCP in the workspace (to
    within the IK's own tolerance)."""
    episode = read_episode(path)
    sent = episode.teleop["sent_joints"]
    sent = sent[~np.isnan(sent).any(axis=1)]
    assert len(sent) > 0
    assert (sent >= JOINT_LIMITS[:, 0] - 1e-9).all() and (sent <= JOINT_LIMITS[:, 1] + 1e-9).all()
    tcps = [tcp_pose(q)[:3, 3] for q in sent]
    assert max(float(np.linalg.norm(DEFAULT_WORKSPACE.clamp(p) - p)) for p in tcps) < 1e-4


def test_a_tiny_checkpoint_trained_on_sim_demos_drives_within_the_safety_limits(
    tiny_checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    from train.policy import LocalPolicy

    policy = LocalPolicy(tiny_checkpoints[1], denoise_steps=2)
    plan = EvalPlan(out=tmp_path / "eval", trials=1, seconds=6.0)
    (trial,) = run_evaluation(plan, policy, settings=SETTINGS, log=lambda line: None)
    assert trial.episode.outcome.stop_reason == "completed", trial.episode.outcome.notes
    assert trial.stats.chunks >= 2 and trial.stats.ticks > 0
    _assert_within_safety_limits(trial.episode.path)
    assert trial.success is not None  # the sim judged it


class Wild:
    """Asks for joint targets far outside the joint limits and the workspace, and a gripper beyond closed."""

    spec = PolicySpec(
        views=("wrist",), memory_frames=0, memory_stride=1, horizon=54, checkpoint="wild/step_000000"
    )

    def predict(self, observation: Observation) -> Chunk:
        rng = np.random.default_rng(len(observation.images["wrist"]))
        action = np.c_[rng.uniform(-8, 8, (54, 6)), np.full(54, -3.0)]
        return Chunk(action, np.zeros((54, 3)), np.zeros((54, 16)))


def test_a_wild_policy_is_held_to_the_arms_limits(tmp_path: Path) -> None:
    plan = EvalPlan(out=tmp_path / "eval", trials=1, seconds=2.0)
    (trial,) = run_evaluation(plan, Wild(), settings=SETTINGS, log=lambda line: None)
    _assert_within_safety_limits(trial.episode.path)
    episode = read_episode(trial.episode.path)
    assert trial.limited > 0.9 * trial.stats.ticks  # nearly every action was cut
    assert (episode.teleop["gripper"] >= 0).all()  # the gripper target is clipped to closed
    # each command moved the TCP at most the per-command step (10 mm) from where the arm was measured
    arm = episode.arm
    steps = np.linalg.norm(np.diff(arm["tcp_position"], axis=0), axis=1)
    assert steps.max() < 0.012


def test_a_succeeding_and_a_crushing_policy_give_the_expected_tables(tmp_path: Path) -> None:
    from collect.eval.oracle import OraclePolicy

    out = tmp_path / "eval"
    for squeeze, label in ((40.0, "gentle"), (250.0, "crushing")):
        plan = EvalPlan(out=out, trials=2, seconds=25.0, seed=11, label=label)

        def oracle(rig: Rig, squeeze: float = squeeze) -> OraclePolicy:
            return OraclePolicy(rig.devices["arm"].world, squeeze_units=squeeze)  # type: ignore[attr-defined]

        done = run_evaluation(plan, oracle, settings=SETTINGS, log=lambda line: None)
        expected = "success" if squeeze == 40.0 else "crushed"
        assert [r.verdict for r in done] == [expected, expected]
        assert all(r.episode.outcome.stop_reason == "completed" for r in done)
        # the trial ends once the sim has decided, not at the time limit
        assert all(r.episode.duration_s < 20.0 for r in done)
    rows = {r.checkpoint: r for r in results(trials_from_folders([out]))}
    gentle, crushing = rows["sim-oracle/squeeze_40 (gentle)"], rows["sim-oracle/squeeze_250 (crushing)"]
    assert (gentle.successes, gentle.trials, crushing.successes, crushing.trials) == (2, 2, 0, 2)
    table = (out / "results.md").read_text()
    assert (
        table.splitlines()[0]
        == "| task | sim-oracle/squeeze_40 (gentle) | sim-oracle/squeeze_250 (crushing) |"
    )
    assert "2/2 (100%, 95% CI 34-100%)" in table and "0/2 (0%, 95% CI 0-66%)" in table


class Operator(TrialControl):
    """Pauses the policy at 0.6 s, resumes it at 1.2 s and takes over at 1.8 s; notes who drove when."""

    def __init__(self) -> None:
        super().__init__()
        self.t0 = 0.0
        self.done: set[str] = set()
        self.sources: list[tuple[float, str]] = []

    def attach(self, rig: Rig, pilot: Pilot) -> None:
        super().attach(rig, pilot)
        rig.subscribe(self._seen)

    def _seen(self, stream: str, sample: object) -> None:
        if isinstance(sample, TeleopCommand) and self.t0:
            source = sample.source + (f" {sample.meta['hold']}" if "hold" in sample.meta else "")
            self.sources.append((time.monotonic() - self.t0, source))

    def poll(self) -> None:
        now = time.monotonic()
        if not self.t0:
            self.t0 = now
        for at, what in ((0.6, "pause"), (1.2, "resume"), (1.8, "take over")):
            if now - self.t0 >= at and what not in self.done:
                self.done.add(what)
                if what == "take over":
                    self.take_over()
                else:
                    self.toggle_pause()


def test_the_operator_pauses_resumes_and_takes_over_mid_trial(tmp_path: Path) -> None:
    operator = Operator()
    plan = EvalPlan(out=tmp_path / "eval", trials=1, seconds=2.6)
    (trial,) = run_evaluation(
        plan, Still(views=("front", "tactile")), settings=SETTINGS, control=operator, log=lambda line: None
    )

    def sources(start: float, end: float) -> set[str]:
        return {source for t, source in operator.sources if start <= t < end}

    assert "policy" in sources(0.2, 0.55) <= {"policy", "policy waiting"}
    assert sources(0.7, 1.15) == {"policy paused"}  # the arm holds its last target
    assert "policy" in sources(1.4, 1.75) <= {"policy", "policy waiting"}  # resumed with a fresh chunk
    assert sources(1.9, 2.5) == {"web"}  # the app's target input holds the arm where the policy left it
    assert "the operator took over" in trial.episode.outcome.notes
    assert trial.episode.outcome.stop_reason == "completed"
