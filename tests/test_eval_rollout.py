"""Rollout: the pilot runs a policy's chunks at the control rate; trials on the sim rig are recorded and scored."""

from __future__ import annotations

import concurrent.futures
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
    """A policy whose chunk k moves joint 1 to k + step/100 rad (so the executed chunk and step show in the
    action). Each request waits for `gate` (open unless a test closes it)."""

    spec = SPEC

    def __init__(self, *, fail_at: int | None = None, shape: int = 7) -> None:
        self.fail_at, self.shape = fail_at, shape
        self.observations: list[Observation] = []
        self.gate = threading.Event()
        self.gate.set()

    def predict(self, observation: Observation) -> Chunk:
        assert self.gate.wait(60), "the test never let the chunk go"
        k = len(self.observations)
        self.observations.append(observation)
        if self.fail_at is not None and k >= self.fail_at:
            raise ConnectionError("the policy server went away")
        action = np.zeros((SPEC.horizon, self.shape))
        action[:, 0] = k + np.arange(SPEC.horizon) / 100
        if self.shape == 7:
            action[:, 6] = 0.5
        return Chunk(action, np.zeros((SPEC.horizon, 3)), np.zeros((SPEC.horizon, 16)))


def _arm() -> ArmState:
    pose = tcp_pose(HOME_JOINTS)
    return ArmState(Stamp(0, 0, 0), HOME_JOINTS.copy(), np.zeros(6), pose[:3, 3], pose[:3, :3])


def _tick(pilot: Pilot) -> TeleopCommand:
    return pilot.next_command(_arm(), GripperState(Stamp(0, 0, 0), 850.0, 850.0), 0)


def _drive(pilot: Pilot, ticks: int, *, wait: bool = True) -> list[TeleopCommand]:
    """Control ticks as the rig runs them; with `wait`, each tick lets a pending chunk finish first."""
    out: list[TeleopCommand] = []
    for _ in range(ticks):
        if wait and pilot._pending is not None:
            concurrent.futures.wait([pilot._pending], timeout=30)
        out.append(_tick(pilot))
    return out


def _stream(pilot: Pilot, policy: Scripted, ticks: int, latency: Callable[[int], int]) -> list[TeleopCommand]:
    """Control ticks with the policy's latency counted in ticks: request k is answered `latency(k)` ticks after
    the tick that made it (its chunk is held back until then, then waited for), however loaded the machine."""
    policy.gate.clear()
    out: list[TeleopCommand] = []
    asked: tuple[concurrent.futures.Future[Any], int] | None = None
    requests = 0
    try:
        for tick in range(ticks):
            pending = pilot._pending
            if asked is not None and pending is asked[0] and tick - asked[1] >= latency(requests - 1):
                policy.gate.set()
                pending.result(timeout=30)
                policy.gate.clear()  # the next request is made at a later tick, after this
            out.append(_tick(pilot))
            if pilot._pending is not None and pilot._pending is not pending:
                asked, requests = (pilot._pending, tick), requests + 1
    finally:
        policy.gate.set()  # nothing is left waiting when the test ends
    return out


def _joint1(command: TeleopCommand) -> float:
    assert command.joints is not None and "hold" not in command.meta
    return float(command.joints[0])


def _chunk_step(command: TeleopCommand) -> tuple[int, int] | None:
    """(chunk, step) of the action a command carries (Scripted's chunk k is at k + step/100); None if held."""
    if "hold" in command.meta:
        return None
    k, step = divmod(round(_joint1(command) * 100), 100)
    return k, step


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


def test_the_pilot_takes_each_chunk_over_at_the_action_for_the_current_tick() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=4 / 30)  # a new chunk every 4 actions
    commands = _drive(pilot, 12)
    assert _holds(commands[:1])  # tick 1 asks; the arm holds where it is until the chunk is there
    np.testing.assert_allclose(commands[0].joints, HOME_JOINTS)  # type: ignore[arg-type]
    first = commands[1]
    assert first is not None and first.joints is not None and first.source == "policy"
    # chunk 0 was computed while the arm held: it runs from its first action; at its step 4 (tick 6) chunk 1
    # is asked, and arriving a tick later it takes over at its step 1, the action for that tick
    joint1 = [_joint1(c) for c in commands[1:]]
    assert joint1[:6] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 1.01])
    assert first.gripper == pytest.approx(425.0)  # the gripper column is the opening / 850
    # the observation: 2 memory frames 3 ticks apart, then the current one, oldest first; the state as
    # the converter writes it
    obs = policy.observations[2]  # asked at tick 10
    assert obs.images["front"].shape == (3, 4, 4, 3) and obs.task == "pick"
    values = obs.images["front"][:, 0, 0, 0].astype(int)
    assert values.tolist() == [4, 7, 10]
    np.testing.assert_allclose(
        obs.state, observation_state(_arm(), GripperState(Stamp(0, 0, 0), 850.0, 850.0))
    )
    assert obs.state[6] == 1.0 and obs.state.shape == (16,)
    assert pilot.stats.chunks == 3 and pilot.stats.ticks == 11 and pilot.stats.latency_ticks == [1, 1, 1]


def _runs(commands: list[TeleopCommand]) -> dict[int, list[int]]:
    """Per chunk, the steps of it the arm was sent, in order."""
    runs: dict[int, list[int]] = {}
    for command in commands:
        sent = _chunk_step(command)
        if sent is not None:
            runs.setdefault(sent[0], []).append(sent[1])
    return runs


@pytest.mark.parametrize("latency", [1, 3, 5])
def test_a_policy_faster_than_half_its_chunk_streams_without_a_single_hold(latency: int) -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=10.0)
    commands = _stream(pilot, policy, 150, lambda k: latency)
    # only the first chunk is waited for; from then on each chunk arrives before the one before runs out
    assert _holds(commands[:latency]) and all("hold" not in c.meta for c in commands[latency:])
    runs = _runs(commands)
    assert runs[0][0] == 0  # asked with the arm still: it runs from its first action
    # every later chunk takes over at the action for its tick, `latency` actions after its observation ...
    assert all(steps[0] == latency for k, steps in runs.items() if k > 0)
    # ... and is replaced once the next one is due: with `latency` ticks and the margin (a quarter of it and a
    # tick) left, or at once where that many are not left; never a few actions into every chunk regardless
    lead = math.ceil(latency * 1.25) + 1
    middle = [len(steps) for k, steps in runs.items() if 0 < k < max(runs)]
    assert middle and set(middle) == {max(SPEC.horizon - lead, latency)}
    stats = pilot.stats
    assert stats.blocked_chunks == 0 and stats.stale_chunks == 0
    assert stats.held_ticks == stats.startup_ticks == latency  # all before the first chunk
    assert stats.held_share == pytest.approx(latency / 150)
    assert stats.latency_ticks == [latency] * stats.chunks


def test_one_slow_chunk_holds_the_arm_once_and_the_pilot_streams_on() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=10.0)
    slow = 6  # request 6 takes 30 ticks, three times the chunk's length; every other one takes 3
    commands = _stream(pilot, policy, 150, lambda k: 30 if k == slow else 3)
    holds = [i for i, c in enumerate(commands) if "hold" in c.meta][3:]  # after the first chunk's wait
    assert holds and holds == list(range(holds[0], holds[-1] + 1))  # the arm held once, in one piece
    assert all("hold" not in c.meta for c in commands[holds[-1] + 1 :])  # and streams on
    # the slow chunk takes over where the arm stopped: the actions the arm waited through are not skipped
    asked = int(policy.observations[slow].images["front"][-1, 0, 0, 0]) - 1  # its frame is its tick's
    carried_out = sum("hold" not in c.meta for c in commands[asked : holds[0]])
    assert _chunk_step(commands[holds[-1] + 1]) == (slow, carried_out)
    stats = pilot.stats
    assert stats.blocked_chunks == 0 and "blocking" not in stats.summary()  # it never switched to blocking
    assert stats.stale_chunks == 0 and stats.held_ticks == 3 + len(holds)


def test_a_chunk_that_arrives_stale_is_dropped_and_the_pilot_goes_on() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=10.0)
    # chunk 0 (9 ticks) is so slow for its 10 actions that chunk 1 is asked at once; chunk 1 (12 ticks)
    # arrives after the arm carried out every action of chunk 0: nothing of it is left to run
    commands = _stream(pilot, policy, 60, lambda k: [9, 12][k] if k < 2 else 3)
    runs = _runs(commands)
    assert runs[0] == list(range(10))  # chunk 0 ran to its end: the stale chunk took nothing from it
    assert 1 not in runs and pilot.stats.stale_chunks == 1
    assert all("hold" not in c.meta for c in commands[-30:])  # the chunks after it stream
    assert len(runs) >= 6


def test_a_policy_slower_than_its_chunk_blocks_and_streams_again_once_it_is_fast() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=10.0)
    # 14 ticks, longer than the 10-action chunk, for five requests; then 3
    commands = _stream(pilot, policy, 260, lambda k: 14 if k < 5 else 3)
    stats = pilot.stats
    # chunks 1-7 are asked while the median of the last five latencies exceeds the chunk (chunk 7 is asked
    # with [14, 14, 14, 3, 3]); each is computed with the arm held still and runs from its first action
    assert stats.blocked_chunks == 7 and "7 blocking" in stats.summary()
    runs = _runs(commands)
    assert all(runs[k] == list(range(10)) for k in range(1, 7))
    assert runs[7][0] == 0 and len(runs[7]) < 10  # streaming is back: chunk 8 takes over from chunk 7
    assert all("hold" not in c.meta for c in commands[-100:])
    assert stats.stale_chunks == 0


def test_the_held_share_counts_the_ticks_the_arm_held_for_want_of_a_chunk() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=10.0)
    # 8 ticks for a 10-action chunk: slower than half the chunk, so the arm holds a little before each one
    commands = _stream(pilot, policy, 120, lambda k: 8)
    held = sum("hold" in c.meta for c in commands)
    stats = pilot.stats
    assert held > 8 and stats.held_ticks == held and stats.ticks == 120 - held
    assert stats.startup_ticks == 8  # the first chunk's wait; the rest are the gaps between chunks
    assert stats.held_share == pytest.approx(held / 120)
    assert f"{stats.ticks} actions sent, {held} ticks held ({held / 120:.1%})" in stats.summary()
    # streaming still holds less than holding still during every inference would (8 of every 18 ticks)
    assert stats.blocked_chunks == 0 and held / 120 < 8 / 18
    pilot.pause()  # paused ticks are the operator's, not the policy's: not held for want of a chunk
    _drive(pilot, 5, wait=False)
    assert pilot.stats.held_ticks == held and pilot.stats.held_share == pytest.approx(held / 120)


def test_pause_drops_the_chunk_and_resume_asks_afresh() -> None:
    policy = Scripted()
    _, frames = _frames()
    pilot = Pilot(policy, SPEC, frames, task="pick", replan_s=1.0)
    _drive(pilot, 3)
    pilot.pause()
    paused = _drive(pilot, 3)
    assert _holds(paused, "paused") and paused[0].joints[0] == pytest.approx(0.01)  # type: ignore[index]
    pilot.resume()
    commands = _drive(pilot, 3)
    assert _holds(commands[:1])  # asks afresh, with the arm held still: the chunk runs from its first action
    assert _joint1(commands[1]) == pytest.approx(1.0)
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
    assert "sim: never grasped" in sidecar["outcome"]["notes"]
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
    assert 0.9 * trial.stats.ticks < trial.limited <= trial.stats.ticks  # nearly every action was cut
    assert (episode.teleop["gripper"] >= 0).all()  # the gripper target is clipped to closed
    # each command moved the TCP at most the per-command step (10 mm) from where the arm was measured
    arm = episode.arm
    steps = np.linalg.norm(np.diff(arm["tcp_position"], axis=0), axis=1)
    assert steps.max() < 0.012


class FarThenStuck:
    """One chunk of 10 actions that all turn the base 1 rad from where the arm is (far beyond the 10 mm step, so
    the arm's limits cut every one), then no answer until `release` is set: the arm holds that far target."""

    spec = PolicySpec(
        views=("wrist",), memory_frames=0, memory_stride=1, horizon=10, checkpoint="far/step_000000"
    )

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls = 0

    def predict(self, observation: Observation) -> Chunk:
        self.calls += 1
        if self.calls > 1:
            assert self.release.wait(60), "the test never let the policy go"
        target = np.r_[observation.state[:6], 1.0]
        target[0] += 1.0
        return Chunk(np.tile(target, (10, 1)), np.zeros((10, 3)), np.zeros((10, 16)))


class Commands(TrialControl):
    """Keeps every command the pilot sent the arm during the trial."""

    def __init__(self) -> None:
        super().__init__()
        self.sent: list[TeleopCommand] = []

    def attach(self, rig: Rig, pilot: Pilot) -> None:
        super().attach(rig, pilot)
        rig.subscribe(self._seen)

    def _seen(self, stream: str, sample: object) -> None:
        if isinstance(sample, TeleopCommand) and sample.source == "policy":
            self.sent.append(sample)


def test_the_safety_limit_count_counts_each_action_sent_once_and_no_held_tick(tmp_path: Path) -> None:
    policy, commands = FarThenStuck(), Commands()
    plan = EvalPlan(out=tmp_path / "eval", trials=1, seconds=2.0)
    (trial,) = run_evaluation(
        plan,
        policy,
        settings=SETTINGS,
        control=commands,
        on_trial=lambda trial: policy.release.set(),
        log=lambda line: None,
    )

    def cut(c: TeleopCommand) -> bool:
        return c.sent_joints is None or not np.allclose(c.sent_joints, c.joints, atol=1e-6)  # type: ignore[arg-type]

    actions = [c for c in commands.sent if "hold" not in c.meta]
    held = [c for c in commands.sent if "hold" in c.meta]
    assert len(actions) == trial.stats.ticks == 10 and trial.limited == 10  # all ten cut, each counted once
    # the arm, still short of the far target, had every held repeat of it cut too: none of those is counted
    assert len(held) == trial.stats.held_ticks and sum(map(cut, held)) > 10
    assert trial.stats.held_share == pytest.approx(len(held) / len(commands.sent))
    notes = trial.episode.outcome.notes
    assert "10/10 actions limited by the arm's safety limits" in notes
    assert f"{len(held)} ticks held ({len(held) / len(commands.sent):.1%})" in notes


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
