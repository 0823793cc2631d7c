"""The Evaluate view: policies served over a real websocket drive the real sim rig through the app's RecordSession;
trials are recorded, judged, reviewed and scored. The last test is the view in a real headless Chromium.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from collect.config import SimCameraConfig
from collect.devices import ArmState, Sample, TeleopCommand
from collect.eval.oracle import OraclePolicy
from collect.eval.policy_process import PolicyError, PolicyProcess
from collect.eval.protocol import EVAL_SEED
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.session import wait_until_live
from collect.sim.world import SimWorld
from tests.policies import Still
from tests.waiting import wait_for
from train.policy import Chunk, Observation, PolicyServer, PolicySpec
from web.evaluate import Evaluation
from web.paths import DataRoot
from web.record import NotAllowed, RecordSession, Setup, app_rig
from web.train import TrainJobs

SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
CHECKPOINT = "fake/step_000001"  # what the fake policies call themselves


class Oracle:
    """The sim's ground-truth pick and place (collect.eval.oracle), with the spec a served policy needs."""

    def __init__(self, world: SimWorld) -> None:
        self.oracle = OraclePolicy(world, squeeze_units=40.0)

    @property
    def spec(self) -> PolicySpec:
        return PolicySpec(("front",), 1, 8, 54, "oracle/step_000000")

    def predict(self, observation: Observation) -> Chunk:
        return self.oracle.predict(observation)


@pytest.fixture
def session(tmp_path: Path) -> Iterator[RecordSession]:
    # small cameras: the observations cross the websocket in well under a chunk's 1.8 s even on
    # a loaded 2-core machine, so the policy's actions are executed rather than arriving too late
    base = app_rig(seed=3)
    small = SimCameraConfig(width=160, height=120)
    rig = replace(base, devices={**base.devices, "front": small, "wrist": small})
    setup = Setup(countdown_s=0, operator="ada")
    with RecordSession(DataRoot(tmp_path / "data"), rig, settings=SETTINGS, setup=setup) as s:
        wait_until_live(s.rig)
        s.claim("a")
        yield s


@pytest.fixture
def evaluation(session: RecordSession) -> Iterator[Evaluation]:
    ev = Evaluation(session, TrainJobs(session.data))
    yield ev
    ev.close()


@contextlib.contextmanager
def serve(policy: Any) -> Iterator[PolicyServer]:
    server = PolicyServer(policy, port=0).start()
    try:
        yield server
    finally:
        server.stop()


def _load(ev: Evaluation, server: PolicyServer) -> None:
    ev.load("a", url=f"ws://127.0.0.1:{server.port}")
    wait_for(lambda: ev.status().policy != "loading")
    status = ev.status()
    assert status.policy == "loaded", status.text


def _commands(session: RecordSession) -> list[TeleopCommand]:
    """Every command the control loop sends to the arm from now on."""
    sent: list[TeleopCommand] = []

    def listen(stream: str, sample: Sample) -> None:
        if isinstance(sample, TeleopCommand):
            sent.append(sample)

    session.rig.subscribe(listen)
    return sent


def _joints(session: RecordSession) -> np.ndarray:
    state = session.rig.latest("arm")
    assert isinstance(state, ArmState)
    return state.joints.copy()


def test_a_trial_records_to_its_time_limit_and_scores_when_kept(
    session: RecordSession, evaluation: Evaluation
) -> None:
    policy = Still(checkpoint=CHECKPOINT)
    with serve(policy) as server:
        with pytest.raises(NotAllowed, match="load a policy first"):
            evaluation.start_trial("a")
        with pytest.raises(NotAllowed, match="watching"):
            evaluation.load("b", url=f"ws://127.0.0.1:{server.port}")
        _load(evaluation, server)
        assert evaluation.status().checkpoint == "fake/step_000001"
        evaluation.configure("a", trials=2, label="still", seconds=4)  # a loaded machine may take 2 s a chunk
        with pytest.raises(NotAllowed, match="watching"):
            evaluation.start_trial("b")
        sent = _commands(session)
        trial = evaluation.start_trial("a")
        assert trial.seed == EVAL_SEED and session.status().state == "recording"
        wait_for(lambda: session.status().state == "review", 60, tick=session)
        status = session.status()
        review = status.review
        assert review is not None and status.trial is not None
        assert review.stop_reason == "completed" and review.duration_s >= 3.9
        assert "time limit (4 s) reached" in review.notes
        assert re.search(r"\[eval\] \d+ chunks.*latency median \d+ ms .*control \d+\.\d Hz", review.notes)
        assert review.notes.endswith("sim: never grasped")
        assert review.sim_success is False and review.success is False  # prefilled from the sim
        assert status.trial.latency_ms is not None and status.trial.control_hz == pytest.approx(30, rel=0.2)
        assert policy.calls >= 1 and any(c.source == "policy" for c in sent)
        assert session.rig.driver is None  # the arm is the operator's input's again
        assert evaluation.scores().done == 0  # the trial under review is not counted yet
        path = session.keep("a")
        assert path.parent == session.data.resolve("recordings", "eval")
        sidecar = read_sidecar(path)
        assert sidecar is not None
        extra = sidecar["episode"]["extra"]
        assert extra["kind"] == "eval" and extra["checkpoint"] == "fake/step_000001"
        assert extra["seed"] == str(EVAL_SEED) and extra["label"] == "still" and extra["trial"] == "0"
        assert sidecar["outcome"]["success"] is False
        scores = evaluation.scores()
        assert scores.done == 1 and "0/1" in scores.table and "fake/step_000001 (still)" in scores.table
        assert scores.tables is not None
        md, csv = scores.tables
        assert "0/1" in md.read_text() and csv.read_text().splitlines()[1].startswith(
            "fake/step_000001 (still),"
        )
        assert session.status().episodes_in_set == 0  # the demos set is untouched

        second = evaluation.start_trial("a")  # trial 2 of 2: the next scene
        assert second.seed == EVAL_SEED + 1 and second.number == 1
        evaluation.stop_trial("a")
        review = session.status().review
        assert review is not None and review.stop_reason == "stopped"
        assert "[eval] stopped by the operator" in review.notes
        session.discard("a")  # a discarded trial is redone on its scene
        assert evaluation.start_trial("a").seed == EVAL_SEED + 1
        wait_for(lambda: session.status().state == "review", 60, tick=session)
        session.keep("a")
        with pytest.raises(NotAllowed, match="all 2 trials of fake/step_000001 \\(still\\)"):
            evaluation.start_trial("a")
        assert "0/2" in evaluation.scores().table


def test_pause_holds_the_arm_and_take_over_hands_it_to_the_target_input(
    session: RecordSession, evaluation: Evaluation
) -> None:
    with serve(Still(checkpoint=CHECKPOINT, drift=0.002)) as server:
        _load(evaluation, server)
        evaluation.configure("a", seconds=60)
        sent = _commands(session)
        evaluation.start_trial("a")
        wait_for(lambda: sum(c.source == "policy" for c in sent) > 10, 60, tick=session)
        moving = _joints(session)
        wait_for(lambda: abs(_joints(session)[0] - moving[0]) > 0.005, 60, what="the policy turning the base")

        evaluation.pause("a")

        def holding() -> bool:  # the pilot sends its last target again, and the arm has reached it
            last = sent[-1]
            return (
                last.meta.get("hold") == "paused"
                and last.joints is not None
                and bool(np.allclose(_joints(session), last.joints, atol=5e-4))
            )

        wait_for(holding, 60, what="the arm at the target it holds while paused")
        count, held, clock = len(sent), _joints(session), session.status().trial
        time.sleep(1.0)
        session.tick()
        status = session.status()
        assert status.trial is not None and status.trial.paused and status.state == "recording"
        paused = sent[count:]  # the pilot sends its last target again every tick: the arm holds
        assert paused and all(c.meta.get("hold") == "paused" for c in paused)
        assert all(np.allclose(c.joints, paused[0].joints) for c in paused)  # type: ignore[arg-type]
        np.testing.assert_allclose(_joints(session), held, atol=1e-3)
        assert clock is not None and status.trial.driving_s == pytest.approx(clock.driving_s, abs=0.05)

        evaluation.resume("a")
        wait_for(lambda: sent[-1].source == "policy" and "hold" not in sent[-1].meta, 60, tick=session)

        evaluation.take_over("a")
        assert session.rig.driver is None
        with pytest.raises(NotAllowed, match="taken over"):
            evaluation.pause("a")
        start = len(sent)
        state = session.rig.latest("arm")
        assert isinstance(state, ArmState)
        goal = state.tcp_position + np.array([0.0, 0.0, 0.04])
        session.set_target("a", goal)  # the gizmo drives now

        def arrived() -> bool:
            s = session.rig.latest("arm")
            return isinstance(s, ArmState) and float(np.linalg.norm(s.tcp_position - goal)) < 0.005

        wait_for(arrived, 60, tick=session)
        assert sent[start:] and all(c.source == "web" for c in sent[start:])
        status = session.status()
        assert status.state == "recording" and status.trial is not None and status.trial.taken_over
        evaluation.stop_trial("a")
        review = session.status().review
        assert review is not None and review.stop_reason == "stopped"
        assert re.search(r"\[eval\] taken over by the operator at \d+\.\d s", review.notes)
        assert "[eval] stopped by the operator" in review.notes and "chunks" in review.notes


def test_the_emergency_stop_ends_a_trial_from_any_tab(session: RecordSession, evaluation: Evaluation) -> None:
    with serve(Still(checkpoint=CHECKPOINT, drift=0.002)) as server:
        _load(evaluation, server)
        evaluation.start_trial("a")
        wait_for(lambda: session.rig.driver is not None)
        session.emergency_stop("b")  # a watching tab
        status = session.status()
        assert status.estopped and status.state == "review" and session.rig.driver is None
        assert status.review is not None and "[app] emergency stop by b" in status.review.notes
        assert status.trial is not None and status.trial.ended == "emergency stop by b"
        session.discard("a")
        with pytest.raises(NotAllowed, match="emergency stop"):
            evaluation.start_trial("a")
        with pytest.raises(ValueError, match=r"label 'a\|b' is not allowed"):
            evaluation.configure("a", label="a|b")
        with pytest.raises(ValueError, match="trials per task"):
            evaluation.configure("a", trials=0)
        assert evaluation.configure("a", label=" no-tactile ").label == "no-tactile"


def test_a_policy_server_that_dies_mid_trial_stops_the_trial_and_the_arm(
    session: RecordSession, evaluation: Evaluation
) -> None:
    server = PolicyServer(Still(checkpoint=CHECKPOINT, drift=0.002), port=0).start()
    try:
        _load(evaluation, server)
        evaluation.configure("a", seconds=60)
        evaluation.start_trial("a")
        wait_for(lambda: (t := session.status().trial) is not None and t.figures.startswith("1 chunks"), 60)
    finally:
        server.stop()
    wait_for(lambda: session.status().state == "review", 60, tick=session)
    status = session.status()
    review, trial = status.review, status.trial
    assert review is not None and trial is not None
    assert review.stop_reason == "stopped" and "[eval] the policy failed" in review.notes
    assert "the arm was stopped" in review.notes
    assert trial.failed and "the policy failed" in trial.ended
    assert status.estopped  # the arm is stopped until the operator releases it
    assert evaluation.status().policy == "failed" and "Load it again" in evaluation.status().text
    session.keep("a")
    session.resume("a")
    with pytest.raises(NotAllowed, match="the policy failed"):
        evaluation.start_trial("a")


def test_bad_policies_are_refused_with_what_to_do(
    session: RecordSession, evaluation: Evaluation, tmp_path: Path
) -> None:
    runs = session.data.area("runs")
    with pytest.raises(PolicyError, match=r"no checkpoint 'nope/step_000001'.*Train tab"):
        evaluation.load("a", checkpoint="nope/step_000001")
    for run, stage, weights in (("s1", 1, b"x"), ("broken", 2, b"not safetensors")):
        folder = runs / run / "checkpoints" / "step_000002"
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"stage": stage}))
        (folder / "model.safetensors").write_bytes(weights)
    assert evaluation.checkpoints() == ["broken/step_000002"]  # only stage-II checkpoints are offered
    with pytest.raises(PolicyError, match="stage-1 checkpoint; the rig needs a stage-II policy"):
        evaluation.load("a", checkpoint="s1/step_000002")
    with pytest.raises(PolicyError, match=r"not a policy server address.*ws://HOST:PORT"):
        evaluation.load("a", url="http://gpu-box:8765")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    evaluation.load("a", url=f"ws://127.0.0.1:{port}")
    wait_for(lambda: evaluation.status().policy != "loading")
    assert "cannot reach the policy server" in evaluation.status().text

    server = PolicyServer(
        Still(checkpoint=CHECKPOINT), port=0, token="s3cret"
    ).start()  # a server that wants its token
    try:
        evaluation.load("a", url=f"ws://127.0.0.1:{server.port}")
        wait_for(lambda: evaluation.status().policy != "loading")
        assert "refused this client: it needs an access token" in evaluation.status().text
        assert "'Server token' field" in evaluation.status().text
        evaluation.load("a", url=f"ws://127.0.0.1:{server.port}", token="s3cret")
        wait_for(lambda: evaluation.status().policy != "loading")
        assert evaluation.status().policy == "loaded"
    finally:
        server.stop()

    evaluation.load("a", checkpoint="broken/step_000002")  # a real `vtam serve-policy` that fails
    assert evaluation.status().policy == "loading"
    wait_for(lambda: evaluation.status().policy != "loading", 120)
    status = evaluation.status()
    assert status.policy == "failed"
    assert status.text.startswith("cannot load the policy: `vtam serve-policy` exited (code 1)"), status.text
    assert "Error" in status.text  # the end of the child's stderr says what broke


def test_a_policy_saved_by_lerobot_train_is_offered_and_served_by_serve_policy_lerobot(
    session: RecordSession, evaluation: Evaluation
) -> None:
    saved = session.data.area("runs") / "act" / "checkpoints" / "000002" / "pretrained_model"
    saved.mkdir(parents=True)
    (saved / "config.json").write_text(json.dumps({"type": "act"}))
    (saved / "model.safetensors").write_bytes(b"not safetensors")
    assert evaluation.checkpoints() == ["act/000002"]
    evaluation.load(
        "a", checkpoint="act/000002"
    )  # a real `vtam serve-policy --lerobot-policy` that refuses it
    wait_for(lambda: evaluation.status().policy != "loading", 120)
    status = evaluation.status()
    assert status.policy == "failed" and "`vtam serve-policy` exited (code 2)" in status.text, status.text
    assert "policy_preprocessor.json" in status.text  # the lerobot loader's own word on what is missing


@pytest.mark.slow
def test_a_policy_process_serves_a_tiny_checkpoint_and_ends_on_sigterm(
    tiny_checkpoints: tuple[Path, Path],
) -> None:
    from train.checkpoints import checkpoint_identity

    process = PolicyProcess(tiny_checkpoints[1], timeout_s=240)
    lines: list[str] = []
    try:
        policy = process.start(lines.append)
        assert policy.spec.checkpoint == checkpoint_identity(tiny_checkpoints[1])
        frames = policy.spec.memory_frames + 1
        rng = np.random.default_rng(0)
        images = {v: rng.integers(0, 255, (frames, 120, 160, 3), dtype=np.uint8) for v in policy.spec.views}
        chunk = policy.predict(Observation(images, np.zeros(16, np.float32), "pick_place_chip"))
        assert chunk.action.shape == (policy.spec.horizon, 7) and np.isfinite(chunk.action).all()
    finally:
        code = process.stop(timeout_s=30)
    assert code == 0  # SIGTERM ends `vtam serve-policy` cleanly
    assert process.pid is not None and process.url is not None and process.url.startswith("ws://127.0.0.1:")
    # an app that dies (even by SIGKILL) closes the child's standard input: the child ends with it
    orphan = PolicyProcess(tiny_checkpoints[1], timeout_s=240)
    orphan.start()
    assert orphan._proc is not None and orphan._proc.stdin is not None
    orphan._proc.stdin.close()
    assert orphan._proc.wait(timeout=30) == 0, list(orphan._output)
    orphan.stop()
    with pytest.raises(
        PolicyError, match=r"cannot load the policy: `vtam serve-policy` exited.*no checkpoint"
    ):
        PolicyProcess(Path("/nonexistent/run")).start()


def test_the_oracle_succeeds_and_the_trial_stops_itself(
    session: RecordSession, evaluation: Evaluation
) -> None:
    world = session.rig.devices["arm"].world  # type: ignore[attr-defined]
    with serve(Oracle(world)) as server:
        _load(evaluation, server)
        evaluation.configure("a", seconds=60)
        evaluation.start_trial("a")
        wait_for(lambda: session.status().state == "review", 60, tick=session)
    status = session.status()
    review, trial = status.review, status.trial
    assert review is not None and trial is not None
    assert review.verdict == "success" and review.success is True and review.stop_reason == "completed"
    assert "[eval] the sim says: success" in review.notes and review.notes.endswith("sim: success")
    assert trial.driving_s < 59
    session.keep("a")
    assert "1/1" in evaluation.scores().table


# ---- in the browser -------------------------------------------------------------------------------------------


def test_the_evaluate_view_in_a_browser(tmp_path: Path) -> None:
    from tests.browser import button, chromium, open_app, screenshot
    from web.app import App, AppOptions

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    base = app_rig()
    small = SimCameraConfig(width=160, height=120)  # as in the session tests: chunks arrive in time
    options = AppOptions(
        data=tmp_path / "data",
        port=port,
        rig=replace(base, devices={**base.devices, "front": small, "wrist": small}),
        settings=SETTINGS,
        setup=Setup(countdown_s=0, operator="ada"),
    )
    with App(options) as app, chromium() as browser:
        world = app.session.rig.devices["arm"].world  # type: ignore[attr-defined]
        with serve(Oracle(world)) as server:
            page = open_app(browser, app.url)
            page.get_by_role("tab", name="Evaluate").click()

            def visible(text: str | re.Pattern[str]) -> Any:
                return page.get_by_text(text).filter(visible=True)

            visible("no stage-II checkpoint yet: train one in the Train tab").first.wait_for()
            field(page, "or server URL").fill(f"ws://127.0.0.1:{server.port}")
            field(page, "Trials per task").fill("1")
            page.keyboard.press("Tab")
            button(page, "Load").click()
            visible(re.compile(r"loaded oracle/step_000000")).first.wait_for()
            visible("trial 1 of 1").first.wait_for()
            button(page, "Start trial").click()
            visible(re.compile(r"● Trial 1 · \d")).first.wait_for()
            visible("Review the trial").first.wait_for(timeout=90_000)  # the sim's verdict ends it
            visible(re.compile("the simulator says: success")).first.wait_for()
            visible(re.compile(r"latency median \d+ ms")).first.wait_for()
            screenshot(page, "evaluate-review")
            button(page, "Keep").click()
            visible("1 of 1 trials done").first.wait_for()
            assert button(page, "Start trial").is_disabled()  # the protocol is complete
            visible(re.compile(r"1/1 \(100%, 95% CI")).first.wait_for()  # the results table
            screenshot(page, "evaluate")
            page_text = page.inner_text("body")
        (episode,) = sorted((app.data.root / "recordings" / "eval").glob("*.mcap"))
        sidecar = read_sidecar(episode)
        assert sidecar is not None and sidecar["outcome"]["success"] is True
        assert sidecar["episode"]["extra"]["checkpoint"] == "oracle/step_000000"
        assert (app.data.root / "recordings" / "eval" / "results.md").is_file()
        assert "recordings/eval/results.csv" in page_text


def field(page: Any, label: str) -> Any:
    """The input in the row of `label` (viser's labels point at no input: their `for` misses its id)."""
    rows = page.locator(".mantine-Flex-root").filter(has=page.locator("label", has_text=label))
    return rows.last.locator("input").first  # the innermost row holding the label comes last
