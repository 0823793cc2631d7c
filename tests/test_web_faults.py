"""Faults the app's recording must survive (issue 8), on the sim rig and the real recorder, without a browser.

The app killed with SIGKILL mid-episode, a camera or the arm unplugged mid-episode, and several tabs pressing
buttons at once. Each checks what is on disk afterwards (complete MCAP files read back by the converter's
reader), what the operator is told, and that the session goes on recording.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from collect.config import RigConfig, SimCameraConfig
from collect.devices import DeviceError, Role
from collect.eval.protocol import EVAL_SEED
from collect.eval.rollout import Pilot
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.recorder.recover import is_complete
from collect.session import silent_streams, wait_until_live
from collect.sim.devices import SimArm, SimCamera
from dataset.episode import read_episode
from tests.policies import Still
from tests.waiting import wait_for
from web.evaluate import EVAL_SET, Evaluation, TrialRun
from web.paths import DataRoot
from web.record import NotAllowed, RecordSession, Review, Setup, app_rig
from web.train import TrainJobs

SETTINGS = RecorderSettings(min_free_bytes=1 << 20, planned_margin=0, reserve_bytes=1 << 20)
SETUP = Setup(countdown_s=0, operator="ada")


def small_rig(seed: int) -> RigConfig:
    """The app's sim rig with small camera images, so that two shared CPU cores keep up."""
    base = app_rig(seed=seed)
    small = SimCameraConfig(width=160, height=120)
    return replace(base, devices={**base.devices, "front": small, "wrist": small})


@pytest.fixture
def session(tmp_path: Path) -> Iterator[RecordSession]:
    with RecordSession(DataRoot(tmp_path / "data"), small_rig(seed=6), settings=SETTINGS, setup=SETUP) as s:
        wait_until_live(s.rig)
        yield s


def _record_and_keep(session: RecordSession, client: str) -> Path:
    """Once a device is back: a new episode records, completes and is kept."""
    session.start(client)
    wait_for(lambda: session.status().counts.get("front", 0) >= 10, 60, what="10 front frames")
    session.tick()
    assert session.status().state == "recording"
    session.stop(client)
    review = session.status().review
    assert review is not None and review.stop_reason == "completed", review
    path = session.keep(client)
    assert is_complete(path) and len(read_episode(path).streams["front"].capture_ns) >= 10
    return path


def _devices_back(session: RecordSession) -> None:
    wait_for(lambda: not silent_streams(session.rig, timeout_s=0.3), tick=session)


# ---- the app killed mid-episode ---------------------------------------------------------------------------

CHILD = """
import sys, time
from pathlib import Path
from collect.session import wait_until_live
from tests.test_web_faults import SETTINGS, SETUP, small_rig
from web.evaluate import EVAL_SET, Evaluation, TrialRun
from web.paths import DataRoot
from web.record import RecordSession

with RecordSession(DataRoot(Path(sys.argv[1])), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
    wait_until_live(session.rig)
    session.claim("tab")
    session.start("tab")
    print("episode", session.status().episode, flush=True)
    while True:  # the app's tick, until the test kills this process
        session.tick()
        assert session.status().state == "recording"
        print("recording", session.recorder.elapsed_s(), flush=True)
        time.sleep(0.1)
"""


def _killed_while_recording(child: str, data: Path) -> tuple[str, float]:
    """Run `child` (it prints the episode's name, then the seconds recorded, ten times a second) until it has
    recorded 3 s, then SIGKILL it; returns the episode's file name and the last seconds it printed."""
    process = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(child), str(data)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).parent.parent,
    )
    try:
        assert process.stdout is not None
        name, recorded = "", 0.0
        for line in process.stdout:
            word, value = line.split()
            if word == "episode":
                name = value
            elif word == "recording" and (recorded := float(value)) >= 3.0:
                break
        else:
            raise AssertionError(
                f"the child stopped before recording 3 s: {process.stderr.read() if process.stderr else ''}"
            )
        os.kill(process.pid, signal.SIGKILL)
        assert process.wait(timeout=10) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return name, recorded


def _twin(path: Path) -> Path:
    """A second interrupted episode beside `path` (a copy of it, sidecar and all)."""
    twin = path.with_name(f"{path.stem}b.mcap")
    shutil.copyfile(path, twin)
    shutil.copyfile(path.with_suffix(".json"), twin.with_suffix(".json"))
    return twin


def _keep_recovered(
    session: RecordSession, review: Review, path: Path, recorded: float, note: str
) -> dict[str, Any]:
    """The recovered episode under review holds all but at most the last second before the kill (the killed
    child had printed `recorded` seconds just before); the operator labels and keeps it like any other, and
    Start waits until then. Returns its sidecar."""
    assert review.stop_reason == "interrupted" and "recovered after the recorder was killed" in review.notes
    assert recorded - 1.0 <= review.duration_s <= recorded + 1.0, (recorded, review.duration_s)
    assert is_complete(path) and review.counts["front"] >= 2 * 30 and review.counts["arm"] >= 2 * 100
    session.claim("a")
    with pytest.raises(NotAllowed, match="review"):
        session.start("a")
    session.label("a", True, note)
    assert session.keep("a") == path
    sidecar = read_sidecar(path)
    assert sidecar is not None and sidecar["status"] == "recovered"
    assert sidecar["outcome"]["success"] is True and note in sidecar["outcome"]["notes"]
    return sidecar


def test_the_app_killed_mid_episode_recovers_it_on_restart_and_offers_it_for_review(tmp_path: Path) -> None:
    data = tmp_path / "data"
    name, recorded = _killed_while_recording(CHILD, data)
    path = data / "recordings" / SETUP.recordings / name
    sidecar = read_sidecar(path)
    assert sidecar is not None and sidecar["status"] == "recording" and not is_complete(path)  # really cut
    twin = _twin(path)  # a second interrupted episode: both are offered, one after the other

    with RecordSession(DataRoot(data), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
        status = session.status()
        review = status.review
        assert status.state == "review" and review is not None and review.path == path
        assert (
            name in status.message and "recovered" in status.message and "keep or discard" in status.message
        )
        assert "1 more after it" in status.message
        episode = read_episode(path)
        assert episode.recovered is None  # complete as it is now: the converter needs no repair
        assert review.counts["front"] == len(episode.streams["front"].capture_ns)
        # the operator labels and keeps it like any other episode; then the session records as before
        _keep_recovered(session, review, path, recorded, "grasped before the crash")
        status = session.status()
        assert status.state == "review" and status.review is not None and status.review.path == twin
        assert f"kept {path.name}; recovered {twin.name}" in status.message
        assert session.discard("a") == twin
        assert session.status().state == "idle"
        wait_until_live(session.rig)
        second = _record_and_keep(session, "a")
        assert sorted(path.parent.glob("*.mcap")) == sorted([path, second])
        assert is_complete(path.parent / ".trash" / twin.name)

    with RecordSession(DataRoot(data), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
        assert session.status().state == "idle" and session.status().review is None  # reviewed once only


CHILD_TRIAL = """
import sys, time
from pathlib import Path
from collect.eval.protocol import EVAL_SEED
from collect.eval.rollout import Pilot
from collect.session import wait_until_live
from tests.policies import Still
from tests.test_web_faults import SETTINGS, SETUP, small_rig
from web.evaluate import EVAL_SET, TrialRun
from web.paths import DataRoot
from web.record import RecordSession

with RecordSession(DataRoot(Path(sys.argv[1])), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
    wait_until_live(session.rig)
    session.claim("tab")
    policy = Still(checkpoint="fake/step_000003")
    pilot = Pilot(policy, policy.spec, session.latest, task="")
    folder = session.data.resolve("recordings", EVAL_SET)
    trial = TrialRun(
        pilot, folder=folder, instruction=SETUP.instruction, number=2, seed=EVAL_SEED + 2, seconds=120, label="still"
    )
    session.start_trial("tab", trial)
    print("episode", session.status().episode, flush=True)
    while True:  # the app's tick, until the test kills this process
        session.tick()
        assert session.status().state == "recording"
        print("recording", session.recorder.elapsed_s(), flush=True)
        time.sleep(0.1)
"""


def test_the_app_killed_mid_trial_offers_the_recovered_trial_for_review_and_scores_it(tmp_path: Path) -> None:
    data = tmp_path / "data"
    name, recorded = _killed_while_recording(CHILD_TRIAL, data)
    folder = data / "recordings" / EVAL_SET
    path = folder / name
    sidecar = read_sidecar(path)
    assert sidecar is not None and sidecar["status"] == "recording" and not is_complete(path)  # really cut
    twin = _twin(path)
    spare = tmp_path / name  # a third copy, cut as it is now, for the end
    shutil.copyfile(path, spare)
    shutil.copyfile(path.with_suffix(".json"), spare.with_suffix(".json"))

    with RecordSession(DataRoot(data), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
        assert session.status().state == "idle"  # the demos set has nothing to recover
        evaluation = Evaluation(session, TrainJobs(session.data))  # the Evaluate view opens the eval folder
        try:
            status = session.status()
            review, trial = status.review, status.trial
            assert status.state == "review" and review is not None and review.path == path
            assert f"recovered trial {name}" in status.message and "1 more after it" in status.message
            # the trial it was, from its sidecar: the Evaluate view shows it as this checkpoint's trial 3
            assert trial is not None and (trial.checkpoint, trial.label) == ("fake/step_000003", "still")
            assert (trial.number, trial.seed) == (2, EVAL_SEED + 2) and "killed" in trial.ended
            assert "pending 2" in evaluation.scores().table  # both unlabelled until they are reviewed
            sidecar = _keep_recovered(session, review, path, recorded, "placed before the crash")
            extra = sidecar["episode"]["extra"]
            assert extra["kind"] == "eval" and extra["checkpoint"] == "fake/step_000003"
            assert (extra["trial"], extra["seed"], extra["label"]) == ("2", str(EVAL_SEED + 2), "still")
            # counted like any trial: in the results table and in results.md, rebuilt when it was kept
            assert (
                "1/1" in evaluation.scores().table and "fake/step_000003 (still)" in evaluation.scores().table
            )
            assert "1/1 (100%" in (folder / "results.md").read_text()

            status = session.status()
            assert status.state == "review" and status.review is not None and status.review.path == twin
            assert status.trial is not None and status.trial.checkpoint == "fake/step_000003"
            assert session.discard("a") == twin  # discarded: not counted, the tables rebuilt without it
            assert "1/1 (100%, 95% CI" in (folder / "results.md").read_text()
            assert "pending" not in evaluation.scores().table
            status = session.status()
            assert status.state == "idle" and status.trial is None
        finally:
            evaluation.close()

    with RecordSession(DataRoot(data), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
        evaluation = Evaluation(session, TrainJobs(session.data))
        try:
            assert session.status().state == "idle" and session.status().review is None  # reviewed once only
        finally:
            evaluation.close()

    # an eval folder first opened by a trial (another app held it when the Evaluate view opened): the
    # recovered trial is offered before the new one starts
    copy = _twin(spare)
    third = folder / copy.name
    copy.rename(third)
    copy.with_suffix(".json").rename(third.with_suffix(".json"))
    with RecordSession(DataRoot(data), small_rig(seed=5), settings=SETTINGS, setup=SETUP) as session:
        wait_until_live(session.rig)
        session.claim("a")
        policy = Still(checkpoint="fake/step_000003")
        pilot = Pilot(policy, policy.spec, session.latest, task="")
        new = TrialRun(pilot, folder=folder, instruction="", number=3, seed=EVAL_SEED + 3, seconds=5)
        with pytest.raises(NotAllowed, match=f"recovered trial {third.name}.*then start the next trial"):
            session.start_trial("a", new)
        status = session.status()
        assert status.state == "review" and status.review is not None and status.review.path == third
        assert status.trial is not None and status.trial.number == 2 and not session.recorder.recording
        pilot.close()


# ---- a device unplugged mid-episode -----------------------------------------------------------------------


@dataclass(frozen=True)
class Unplug:
    """One way a device goes away mid-episode, and what the operator must be told."""

    name: str
    stream: str  # the stream that goes silent
    cut: Callable[[RecordSession, pytest.MonkeyPatch], Callable[[], None]]  # the fault; returns its repair
    says: str  # the device's own error, in the episode's notes and the banner
    banner: str  # how the banner starts (a regex): the rig may stop the arm before the stream's silence shows
    stops_arm: bool  # never steer an arm whose state cannot be seen; a lost camera leaves it to the operator
    frames: int  # the silent stream's frames the kept episode holds at least (0.5 s of it)


def _unplug(role: Role) -> Callable[[RecordSession, pytest.MonkeyPatch], Callable[[], None]]:
    def cut(session: RecordSession, monkeypatch: pytest.MonkeyPatch) -> Callable[[], None]:
        device = session.rig.devices[role]
        assert isinstance(device, SimCamera | SimArm)
        device.unplugged.set()
        return device.unplugged.clear

    return cut


def _arm_state_lost(session: RecordSession, monkeypatch: pytest.MonkeyPatch) -> Callable[[], None]:
    """The arm still takes commands but its state no longer arrives."""
    arm = session.rig.devices["arm"]

    def lost(timeout_s: float = 1.0) -> None:
        time.sleep(0.05)
        raise DeviceError("sim-arm: no state report (link lost)")

    monkeypatch.setattr(arm, "read", lost)
    return monkeypatch.undo


LOST, RIG_STOP = "DEVICE LOST", "DEVICE LOST|EMERGENCY STOP by the rig"
UNPLUGS = [
    Unplug("camera", "front", _unplug("front"), "sim-front disconnected", LOST, stops_arm=False, frames=5),
    Unplug("arm", "arm", _unplug("arm"), "sim-arm disconnected", RIG_STOP, stops_arm=True, frames=20),
    Unplug(
        "arm-state", "arm", _arm_state_lost, "no state report (link lost)", LOST, stops_arm=True, frames=20
    ),
]


@pytest.mark.parametrize("unplug", UNPLUGS, ids=[u.name for u in UNPLUGS])
def test_a_device_lost_mid_episode_keeps_it_says_which_and_records_again_once_back(
    session: RecordSession, monkeypatch: pytest.MonkeyPatch, unplug: Unplug
) -> None:
    arm = session.rig.devices["arm"]
    assert isinstance(arm, SimArm)
    session.claim("a")
    session.start("a")
    wait_for(
        lambda: session.status().counts.get(unplug.stream, 0) >= unplug.frames,
        60,
        what=f"{unplug.frames} {unplug.stream} messages before the cut",
    )
    repair = unplug.cut(session, monkeypatch)
    wait_for(lambda: session.status().state == "review", tick=session)
    status = session.status()
    review = status.review
    assert review is not None and review.stop_reason == "device_error"
    assert unplug.says in review.notes and unplug.says in status.message
    assert re.match(unplug.banner, status.message), status.message
    if status.message.startswith("DEVICE LOST"):
        assert f"no data from {unplug.stream}" in review.notes
        assert "Reconnect it" in status.message and review.path.name in status.message
    assert status.estopped == arm.world.halted == unplug.stops_arm  # the rig stopped the arm itself, or not
    assert ("release the emergency stop" in status.message) == unplug.stops_arm
    sidecar = read_sidecar(review.path)
    assert sidecar is not None and sidecar["status"] == "complete"
    assert len(read_episode(review.path).streams[unplug.stream].capture_ns) >= unplug.frames
    first = session.keep("a")
    refusal = "emergency stop" if unplug.stops_arm else f"no data from {unplug.stream}.*reconnect it"
    with pytest.raises(NotAllowed, match=refusal):
        session.start("a")  # it would stop again at once
    assert session.status().state == "idle"
    repair()
    _devices_back(session)
    if unplug.stops_arm:
        with pytest.raises(NotAllowed, match="emergency stop"):
            session.start("a")
        session.resume("a")
        assert not arm.world.halted
    second = _record_and_keep(session, "a")
    assert first != second and is_complete(first)


# ---- several tabs at once -----------------------------------------------------------------------------------


def test_several_tabs_pressing_buttons_at_once_make_one_recording_and_one_state(
    session: RecordSession,
) -> None:
    folder = session.data.resolve("recordings", SETUP.recordings)
    kept: list[Path] = []
    discarded: list[Path] = []
    problems: list[str] = []
    done = threading.Event()

    def tab(client: str, seed: int) -> None:
        rng = random.Random(seed)
        actions: list[Callable[[], object]] = [
            lambda: session.claim(client, force=True),
            lambda: session.start(client),
            lambda: session.stop(client),
            lambda: kept.append(session.keep(client)),
            lambda: discarded.append(session.discard(client)),
            lambda: session.label(client, rng.choice([True, False, None]), f"by {client}"),
            lambda: session.release(client),  # the tab closed or lost its connection
            lambda: session.resume(client),
            lambda: session.status(),
        ]
        while not done.is_set():
            try:
                if rng.random() < 0.01:
                    session.emergency_stop(client)
                else:
                    rng.choice(actions)()
            except NotAllowed:
                pass
            except Exception as e:  # anything else is a bug of the session
                problems.append(f"{client}: {e!r}")
            time.sleep(rng.uniform(0, 0.03))

    def app_tick() -> None:
        while not done.is_set():
            session.tick()
            time.sleep(0.02)

    def check() -> None:
        """The invariants, from outside, all along: one state, at most one recording, on disk too."""
        while not done.is_set():
            with session._lock:
                state, recording = session.status().state, session.recorder.recording
                if (state == "recording") != recording:
                    problems.append(
                        f"state {state} while the recorder is {'' if recording else 'not '}recording"
                    )
                open_files = [
                    p.name
                    for p in folder.glob("*.mcap")
                    if (read_sidecar(p) or {}).get("status") == "recording"
                ]
                if len(open_files) > (1 if recording else 0):
                    problems.append(f"recording {open_files} at once (state {state})")
            time.sleep(0.01)

    threads = [threading.Thread(target=tab, args=(f"tab-{i}", i)) for i in range(4)]
    threads += [threading.Thread(target=app_tick), threading.Thread(target=check)]
    for t in threads:
        t.start()
    # until the tabs have finished a few episodes between them (at least 4 s of their random clicking)
    started = time.monotonic()
    wait_for(
        lambda: (len(kept) + len(discarded) >= 3 and time.monotonic() - started >= 4.0) or problems,
        300,
        what="three episodes kept or discarded by the tabs",
    )
    done.set()
    for t in threads:
        t.join(timeout=10)
    assert not any(t.is_alive() for t in threads)
    assert not problems, problems[:5]

    session.claim("last", force=True)
    state = session.status().state
    assert state in ("idle", "countdown", "recording", "review", "reset")
    if state == "recording":
        session.stop("last")
    if session.status().state == "review":
        kept.append(session.keep("last"))
    session.resume("last")
    assert session.status().state == "idle" and not session.recorder.recording
    assert len(kept) + len(discarded) >= 3, "the tabs hardly recorded: the test proves nothing"
    assert sorted(folder.glob("*.mcap")) == sorted(kept)  # exactly the episodes kept, none lost or doubled
    assert sorted(p.name for p in (folder / ".trash").glob("*.mcap")) == sorted(p.name for p in discarded)
    for path in kept:
        sidecar = read_sidecar(path)
        assert is_complete(path) and sidecar is not None and sidecar["status"] == "complete", path
        with path.open(
            "rb"
        ) as f:  # every message readable (some last milliseconds: the converter refuses those)
            assert sum(1 for _ in make_reader(f).iter_messages()) > 0

    # a tab that disconnects mid-recording leaves the recording running; another tab stops it
    session.release("last")
    _devices_back(session)
    assert session.claim("a")
    session.start("a")
    session.release("a")
    time.sleep(0.3)
    session.tick()
    assert session.status().state == "recording" and session.status().controller is None
    assert session.claim("b")
    session.stop("b")
    review = session.status().review
    assert review is not None and review.stop_reason == "completed"
    assert is_complete(session.keep("b"))
